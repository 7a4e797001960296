"""Writes another fixture set of the same format as ../shared/fixtures, to check that the suite reads shapes,
names, cases and tolerances from manifest.json instead of relying on the shipped fixtures' values.

    python3 tests/python/make_alternate_fixtures.py SRC DST
    FIXTURES_DIR=DST cargo test --release --workspace --locked

What changes (everything without the reference PyTorch models, which these machines do not have):
- masked_attention, vq_nearest_code, sam_preprocess and cotracker_resize are regenerated from scratch with
  other seeds, shapes, group layouts, cases and sizes, by numpy (float64, from the formulas in the manifest)
  and Pillow (the SAM resize);
- the model fixtures keep their tensors, but their cases are renamed (`square` -> `native`, `nonsquare` ->
  `wide`, `up`/`down` -> `grow`/`shrink`) so no test can find them by the shipped names;
- every other file is linked unchanged.
"""

import json
import shutil
import struct
import sys
from pathlib import Path

import numpy as np
from PIL import Image

DTYPES = {"F32": np.float32, "I64": np.int64, "U8": np.uint8, "BOOL": np.bool_}
NAMES = {np.dtype(v): k for k, v in DTYPES.items()}


def read_safetensors(path):
    data = Path(path).read_bytes()
    (length,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + length])
    body = data[8 + length :]
    out = {}
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        start, end = entry["data_offsets"]
        out[name] = np.frombuffer(body[start:end], dtype=DTYPES[entry["dtype"]]).reshape(entry["shape"])
    return out


def write_safetensors(path, tensors):
    header, chunks, offset = {}, [], 0
    for name in sorted(tensors):
        array = np.ascontiguousarray(tensors[name])
        raw = array.tobytes()
        header[name] = {"dtype": NAMES[array.dtype], "shape": list(array.shape), "data_offsets": [offset, offset + len(raw)]}
        chunks.append(raw)
        offset += len(raw)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    Path(path).write_bytes(struct.pack("<Q", len(text)) + text + b"".join(chunks))


def describe(array, meaning, tolerance=None, role="output"):
    entry = {"shape": list(array.shape), "dtype": str(np.asarray(array).dtype), "role": role, "meaning": meaning}
    if tolerance is not None:
        entry["tolerance"] = {"max_abs": tolerance, "max_rel": 1e-4}
    return entry


def masked_attention(fixture, rng):
    b, h, d = 1, 2, 16
    layouts = {
        "pwke": [13, 21, 14],
        "cv": [7, 5, 9, 6, 4, 4, 3, 10],
    }
    s = sum(layouts["pwke"])
    assert sum(layouts["cv"]) == s
    tensors, metas = {}, {}
    q = (1.5 * rng.standard_normal((b, h, s, d))).astype(np.float32)
    k, v, dout = (rng.standard_normal((b, h, s, d)).astype(np.float32) for _ in range(3))
    for name, array in [("q", q), ("k", k), ("v", v), ("dout", dout)]:
        tensors[name] = array
        metas[name] = describe(array, f"{name} [B,H,S,D]", role="input")
    fixture["config"].update({"B": b, "H": h, "S": s, "D": d})
    for mask_name, sizes in layouts.items():
        layout = fixture["config"]["masks"][mask_name]
        allowed = np.array(layout["allowed"], dtype=bool)
        layout["group_sizes"] = sizes
        layout["group_offsets"] = list(np.cumsum([0] + sizes[:-1]).tolist())
        groups = np.repeat(np.arange(len(sizes)), sizes)
        mask = allowed[groups][:, groups]
        q64, k64, v64, g64 = (x.astype(np.float64) for x in (q, k, v, dout))
        scores = np.einsum("bhid,bhjd->bhij", q64, k64) / np.sqrt(d)
        scores = np.where(mask, scores, -np.inf)
        top = scores.max(-1, keepdims=True)
        lse = (top + np.log(np.exp(scores - top).sum(-1, keepdims=True)))[..., 0]
        p = np.exp(scores - lse[..., None])
        out = p @ v64
        dv = np.einsum("bhij,bhid->bhjd", p, g64)
        dp = g64 @ v64.transpose(0, 1, 3, 2)
        ds = p * (dp - (dp * p).sum(-1, keepdims=True))
        dq = ds @ k64 / np.sqrt(d)
        dk = np.einsum("bhij,bhid->bhjd", ds, q64) / np.sqrt(d)
        results = {
            "group_ids": (groups.astype(np.int64), None),
            "allowed": (allowed, None),
            "mask": (mask, None),
            "out": (out.astype(np.float32), 2e-5),
            "lse": (lse.astype(np.float32), 2e-5),
            "dq": (dq.astype(np.float32), 2e-5),
            "dk": (dk.astype(np.float32), 2e-5),
            "dv": (dv.astype(np.float32), 2e-5),
        }
        for short, (array, tolerance) in results.items():
            tensors[f"{mask_name}_{short}"] = array
            metas[f"{mask_name}_{short}"] = describe(array, f"{mask_name} {short}", tolerance)
    fixture["tensors"] = metas
    return tensors


def vq_nearest_code(fixture, rng):
    n, d, k = 300, 16, 12
    beta, decay, eps = 0.3, 0.95, 1e-5
    codebook = (rng.integers(-16, 17, (k, d)) / 8.0).astype(np.float32)
    codebook[k - 1] += 40.0  # far away and unused
    z = (codebook[rng.integers(0, k - 1, n)] + 0.3 * rng.standard_normal((n, d))).astype(np.float32)
    ties = []
    for row in rng.choice(n, 5, replace=False):
        a, c = sorted(rng.choice(k - 1, 2, replace=False))
        z[row] = (codebook[a] + codebook[c]) / 2  # dyadic, exactly equidistant
        ties.append({"row": int(row), "codes": [int(a), int(c)]})
    exact = int(rng.integers(0, n))
    while exact in [t["row"] for t in ties]:
        exact = int(rng.integers(0, n))
    code = int(rng.integers(0, k - 1))
    z[exact] = codebook[code]
    z64, e64 = z.astype(np.float64), codebook.astype(np.float64)
    distances = ((z64[:, None, :] - e64[None]) ** 2).sum(-1)
    indices = distances.argmin(1)  # numpy keeps the first (lowest) index on ties
    for t in ties:
        t["dist2"] = float(distances[t["row"], t["codes"][0]])
        assert distances[t["row"], t["codes"][0]] == distances[t["row"], t["codes"][1]]
    # Other rows need a clear best code, as in the shipped set.
    sorted_d = np.sort(distances, 1)
    tie_rows = {t["row"] for t in ties}
    for i in range(n):
        if i not in tie_rows:
            assert sorted_d[i, 1] - sorted_d[i, 0] >= 1e-3, i
    q = e64[indices]
    loss = ((z64 - q) ** 2).mean()
    g = rng.standard_normal((n, d)).astype(np.float32)
    grad_z_total = g.astype(np.float64) + 2 * beta * (z64 - q) / (n * d)
    grad_codebook_total = np.zeros((k, d))
    np.add.at(grad_codebook_total, indices, 2 * (q - z64) / (n * d))
    counts = np.bincount(indices, minlength=k)
    sums = np.zeros((k, d))
    np.add.at(sums, indices, z64)
    cluster_init = rng.uniform(1, 30, k).astype(np.float32)
    avg_init = (rng.standard_normal((k, d)) * 3).astype(np.float32)
    cluster_new = cluster_init + (1 - decay) * (counts - cluster_init.astype(np.float64))
    avg_new = avg_init + (1 - decay) * (sums - avg_init.astype(np.float64))
    total = cluster_new.sum()
    smoothed = (cluster_new + eps) / (total + k * eps) * total
    codebook_new = avg_new / smoothed[:, None]
    f32 = np.float32
    tensors = {
        "z": z, "codebook": codebook, "distances": distances.astype(f32), "indices": indices.astype(np.int64),
        "quantized": q.astype(f32), "codebook_loss": np.array([loss], f32), "commitment_loss": np.array([loss], f32),
        "loss_vq": np.array([loss * (1 + beta)], f32), "g": g, "grad_z_downstream": g,
        "grad_codebook_downstream": np.zeros((k, d), f32), "grad_z_total": grad_z_total.astype(f32),
        "grad_codebook_total": grad_codebook_total.astype(f32), "ema_cluster_size_init": cluster_init,
        "ema_embed_avg_init": avg_init, "ema_counts": counts.astype(np.int64), "ema_embed_sum": sums.astype(f32),
        "ema_cluster_size_new": cluster_new.astype(f32), "ema_embed_avg_new": avg_new.astype(f32),
        "ema_codebook_new": codebook_new.astype(f32),
    }
    inputs = {"z", "codebook", "g", "ema_cluster_size_init", "ema_embed_avg_init"}
    fixture["config"].update({"N": n, "D": d, "K": k, "beta": beta, "decay": decay, "eps": eps})
    fixture["ties"] = {"rows": ties, "exact_code_row": {"row": exact, "code": code}}
    fixture["tensors"] = {
        name: describe(a, name, None if a.dtype != np.float32 or name in inputs else 1e-5,
                       role="input" if name in inputs else "output")
        for name, a in tensors.items()
    }
    return tensors


def sam_preprocess(fixture, rng):
    target = 48
    cases = [("shrink", 90, 61), ("grow", 20, 33), ("tall", 140, 47)]
    mean = np.array(fixture["config"]["pixel_mean"])
    std = np.array(fixture["config"]["pixel_std"])
    tensors, metas = {}, {}
    for name, h, w in cases:
        image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        scale = target / max(h, w)
        nh, nw = int(h * scale + 0.5), int(w * scale + 0.5)
        resized = np.asarray(Image.fromarray(image).resize((nw, nh), Image.BILINEAR))
        tensor = np.zeros((1, 3, target, target), np.float32)
        tensor[0, :, :nh, :nw] = ((resized - mean) / std).transpose(2, 0, 1)
        for short, array, tol, role in [("image_rgb_u8", image, None, "input"), ("resized_u8", resized, None, "output"),
                                        ("tensor", tensor, 1e-5, "output")]:
            tensors[f"{name}_{short}"] = array
            metas[f"{name}_{short}"] = describe(array, f"{name} {short}", tol, role)
    fixture["config"]["target_length"] = target
    fixture["config"]["cases"] = [{"name": n, "h": h, "w": w} for n, h, w in cases]
    fixture["tensors"] = metas
    return tensors


def cotracker_resize(fixture, rng):
    t, h, w, mh, mw = 2, 29, 71, 40, 56
    video = rng.integers(0, 256, (1, t, 3, h, w), dtype=np.uint8)

    def axis(n_in, n_out):
        pos = np.arange(n_out) * ((n_in - 1) / (n_out - 1))
        low = np.clip(np.floor(pos).astype(int), 0, n_in - 1)
        return low, np.minimum(low + 1, n_in - 1), pos - low

    y0, y1, fy = axis(h, mh)
    x0, x1, fx = axis(w, mw)
    data = video.astype(np.float64)
    top = data[..., y0, :][..., x0] * (1 - fx) + data[..., y0, :][..., x1] * fx
    bottom = data[..., y1, :][..., x0] * (1 - fx) + data[..., y1, :][..., x1] * fx
    resized = (top * (1 - fy)[:, None] + bottom * fy[:, None]).astype(np.float32)
    queries = np.array([[[0, 3.5, 7.25], [1, 60.0, 20.0], [1, 0.0, 28.0], [0, 70.0, 0.5]]], np.float32)
    scaled = queries.astype(np.float64).copy()
    scaled[:, :, 1] *= (mw - 1) / (w - 1)
    scaled[:, :, 2] *= (mh - 1) / (h - 1)
    fixture["config"].update({"T": t, "hw": [h, w], "model_resolution": [mh, mw]})
    tensors = {"video_u8": video, "resized": resized, "queries": queries, "queries_scaled": scaled.astype(np.float32)}
    fixture["tensors"] = {
        "video_u8": describe(video, "video", role="input"),
        "resized": describe(resized, "resized 0..255", 1e-3),
        "queries": describe(queries, "queries (t, x, y)", role="input"),
        "queries_scaled": describe(tensors["queries_scaled"], "scaled queries", 1e-5),
    }
    return tensors


def rename_cases(fixture, src, renames):
    def rename(name):
        for old, new in renames.items():
            if name.startswith(old + "_"):
                return new + name[len(old):]
        return name

    tensors = read_safetensors(src / fixture["files"]["io"])
    fixture["tensors"] = {rename(name): meta for name, meta in fixture["tensors"].items()}
    for case in fixture["config"].get("cases", []):
        case["name"] = renames.get(case["name"], case["name"])
    return {rename(name): array for name, array in tensors.items()}


def main(src, dst):
    src, dst = Path(src), Path(dst)
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for path in src.iterdir():
        (dst / path.name).symlink_to(path.resolve())
    manifest = json.loads((src / "manifest.json").read_text())
    rng = np.random.default_rng(20261217)
    fixtures = manifest["fixtures"]
    generated = {
        "masked_attention": masked_attention(fixtures["masked_attention"], rng),
        "vq_nearest_code": vq_nearest_code(fixtures["vq_nearest_code"], rng),
        "sam_preprocess": sam_preprocess(fixtures["sam_preprocess"], rng),
        "cotracker_resize": cotracker_resize(fixtures["cotracker_resize"], rng),
        "depth_anything_v2_tiny": rename_cases(fixtures["depth_anything_v2_tiny"], src, {"square": "native", "nonsquare": "wide"}),
        "depth_anything_v2_preprocess": rename_cases(fixtures["depth_anything_v2_preprocess"], src, {"up": "grow", "down": "shrink"}),
    }
    for name, tensors in generated.items():
        file = fixtures[name]["files"]["io"]
        (dst / file).unlink()
        write_safetensors(dst / file, tensors)
    (dst / "manifest.json").unlink()
    (dst / "manifest.json").write_text(json.dumps(manifest, indent=1))
    print(f"wrote {dst}: {', '.join(generated)} regenerated or renamed")


if __name__ == "__main__":
    main(*sys.argv[1:3])

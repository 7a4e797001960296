"""Independent references for the preprocessing resizes, computed by the real libraries.

Reads `cases.json` in the directory given as the only argument; each case names a raw uint8 HWC image
(`<name>.u8`, frames stacked) and what to do with it. Writes `<name>.out` (raw little-endian float32, or
uint8 for PIL) and `sizes.json` (the output size each case's own size rule gives).

- depth:     Depth-Anything V2's image2tensor: /255 in float64, cv2.resize INTER_CUBIC to the lower-bound
             multiple-of-14 size, ImageNet normalisation, float32, CHW.
- sam:       SAM's ResizeLongestSide: Pillow's Image.resize(BILINEAR) to int(side * t / max + 0.5), uint8 HWC.
- openvla:   OpenVLA's processor (`resize-naive`): Pillow's Image.resize((t, t), BICUBIC), uint8 HWC in
             `<name>.out`; then torchvision's ToTensor (x / 255 in float32) and Normalize with ImageNet's
             mean/std for DINOv2 and 0.5/0.5 for SigLIP, stacked to 6 channels, float32 CHW in `<name>.f32`.
- cotracker: CoTracker's F.interpolate(bilinear, align_corners=True), written here in numpy float64
             straight from its definition (torch is not installed for the tests), per frame, CHW.
"""

import json
import sys
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

MEAN = np.array([0.485, 0.456, 0.406])
STD = np.array([0.229, 0.224, 0.225])


def depth_size(h, w, target, multiple=14):
    scale = max(target / h, target / w)

    def constrain(x, minimum):
        y = int(np.round(x / multiple) * multiple)
        if y < minimum:
            y = int(np.ceil(x / multiple) * multiple)
        return y

    return constrain(scale * h, target), constrain(scale * w, target)


def depth(image, target):
    h, w = image.shape[:2]
    out_h, out_w = depth_size(h, w, target)
    resized = cv2.resize(image.astype(np.float64) / 255.0, (out_w, out_h), interpolation=cv2.INTER_CUBIC)
    normalised = (resized - MEAN) / STD
    return normalised.astype(np.float32).transpose(2, 0, 1), (out_h, out_w)


def sam(image, target):
    h, w = image.shape[:2]
    scale = target / max(h, w)
    out_h, out_w = int(h * scale + 0.5), int(w * scale + 0.5)
    resized = np.asarray(Image.fromarray(image).resize((out_w, out_h), Image.BILINEAR))
    return resized.astype(np.uint8), (out_h, out_w)


def openvla(image, target):
    resized = np.asarray(Image.fromarray(image).resize((target, target), Image.BICUBIC)).astype(np.uint8)
    x = resized.astype(np.float32) / np.float32(255.0)
    dino = (x - MEAN.astype(np.float32)) / STD.astype(np.float32)
    siglip = (x - np.float32(0.5)) / np.float32(0.5)
    stacked = np.concatenate([dino, siglip], axis=2).astype(np.float32).transpose(2, 0, 1)
    return resized, np.ascontiguousarray(stacked), (target, target)


def align_corners_axis(n_in, n_out):
    """Source index pairs and weights of a linear resize with align_corners=True."""
    if n_out == 1:
        position = np.zeros(1)
    else:
        position = np.arange(n_out) * ((n_in - 1) / (n_out - 1))
    low = np.clip(np.floor(position).astype(int), 0, n_in - 1)
    high = np.minimum(low + 1, n_in - 1)
    frac = position - low
    return low, high, frac


def cotracker(frame, out_h, out_w):
    h, w = frame.shape[:2]
    y0, y1, fy = align_corners_axis(h, out_h)
    x0, x1, fx = align_corners_axis(w, out_w)
    data = frame.astype(np.float64)
    top = data[y0][:, x0] * (1 - fx)[None, :, None] + data[y0][:, x1] * fx[None, :, None]
    bottom = data[y1][:, x0] * (1 - fx)[None, :, None] + data[y1][:, x1] * fx[None, :, None]
    out = top * (1 - fy)[:, None, None] + bottom * fy[:, None, None]
    return out.astype(np.float32).transpose(2, 0, 1)


def main(folder):
    folder = Path(folder)
    cases = json.loads((folder / "cases.json").read_text())
    sizes = {}
    for case in cases:
        name, frames, h, w = case["name"], case["frames"], case["h"], case["w"]
        images = np.fromfile(folder / f"{name}.u8", dtype=np.uint8).reshape(frames, h, w, 3)
        if case["kind"] == "depth":
            out, size = depth(images[0], case["target"])
        elif case["kind"] == "sam":
            out, size = sam(images[0], case["target"])
        elif case["kind"] == "openvla":
            out, planes, size = openvla(images[0], case["target"])
            planes.tofile(folder / f"{name}.f32")
        elif case["kind"] == "cotracker":
            out = np.stack([cotracker(f, case["out_h"], case["out_w"]) for f in images])
            size = (case["out_h"], case["out_w"])
        else:
            raise SystemExit(f"unknown case kind {case['kind']!r}")
        np.ascontiguousarray(out).tofile(folder / f"{name}.out")
        sizes[name] = list(size)
    (folder / "sizes.json").write_text(json.dumps(sizes))


if __name__ == "__main__":
    main(sys.argv[1])

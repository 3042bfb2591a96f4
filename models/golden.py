"""Golden outputs: fixed synthetic inputs (reproducible bit for bit in any language) and the
statistics + sampled values of the reference outputs for them, stored in models/golden/*.json.

Inputs (documented in models/README.md; the Rust tests rebuild them the same way):

* XFeat: image [1,3,480,640] f32, value at (c, y, x) = f32(v) / 255.0 with
  v = (7*x + 13*y + 29*c) mod 256, computed in integers, then one f32 division.
* EfficientNet-Lite0: image [1,3,224,224] f32, value = (f32(v) / 255.0 - 0.5) / 0.5 with the same
  v, each step in f32 (this is the normalisation the caller applies to u8 pixels).

Only numpy is needed here; parity.py (torch) writes the files, check_golden.py (onnxruntime) reads them.
"""

from __future__ import annotations

import json
import os
import re

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
GOLDEN_DIR = os.path.join(HERE, "golden")
SAMPLES = 20
SAMPLE_SEED = 20231106

INPUT_FORMULA = "v = (7*x + 13*y + 29*c) mod 256 (integers); pixel (c, y, x) of image 0"


def pattern_u8(height: int, width: int) -> np.ndarray:
    """[3, H, W] uint8 test pattern v = (7x + 13y + 29c) mod 256."""
    c = np.arange(3).reshape(3, 1, 1)
    y = np.arange(height).reshape(1, height, 1)
    x = np.arange(width).reshape(1, 1, width)
    return ((7 * x + 13 * y + 29 * c) % 256).astype(np.uint8)


def xfeat_input() -> np.ndarray:
    return (pattern_u8(480, 640).astype(np.float32) / np.float32(255.0))[None]


def effnet_input() -> np.ndarray:
    v = pattern_u8(224, 224).astype(np.float32)
    return ((v / np.float32(255.0) - np.float32(0.5)) / np.float32(0.5))[None]


INPUTS = {
    "xfeat": {"fn": xfeat_input, "shape": [1, 3, 480, 640], "value": "f32(v) / 255.0"},
    "efficientnet_lite0": {"fn": effnet_input, "shape": [1, 3, 224, 224], "value": "(f32(v) / 255.0 - 0.5) / 0.5, each step in f32"},
}


def summarise(array: np.ndarray, seed: int) -> dict:
    """Shape, mean, std, min, max and SAMPLES values at seeded positions of one output."""
    a64 = array.astype(np.float64)
    rng = np.random.default_rng(seed)
    flat = sorted(int(i) for i in rng.choice(array.size, size=min(SAMPLES, array.size), replace=False))
    return {
        "shape": list(array.shape),
        "mean": float(a64.mean()),
        "std": float(a64.std()),
        "min": float(a64.min()),
        "max": float(a64.max()),
        "samples": [
            {"index": [int(i) for i in np.unravel_index(k, array.shape)], "flat": k, "value": float(array.flat[k])}
            for k in flat
        ],
    }


def write(model: str, outputs: dict[str, np.ndarray], reference: str) -> str:
    spec = INPUTS[model]
    doc = {
        "model": model,
        "onnx": f"models/{model}.onnx",
        "reference": reference,
        "input": {"name": "image", "dtype": "float32", "shape": spec["shape"], "pattern": INPUT_FORMULA, "value": spec["value"]},
        "outputs": {name: summarise(arr, SAMPLE_SEED + i) for i, (name, arr) in enumerate(outputs.items())},
    }
    os.makedirs(GOLDEN_DIR, exist_ok=True)
    path = os.path.join(GOLDEN_DIR, f"{model}.json")
    with open(path, "w") as f:
        f.write(_dumps_compact_samples(doc) + "\n")
    return path


def _dumps_compact_samples(doc: dict) -> str:
    """JSON with one line per sample and per shape, readable in a diff."""
    text = json.dumps(doc, indent=1)
    # Collapse every innermost list and every sample object onto one line.
    text = re.sub(r"\[\s+([^\[\]{}]*?)\s+\]", lambda m: "[" + re.sub(r"\s+", " ", m.group(1)) + "]", text)
    text = re.sub(r"\{\s+(\"index\"[^{}]*?)\s+\}", lambda m: "{" + re.sub(r"\s+", " ", m.group(1)) + "}", text)
    return text


def read(model: str) -> dict:
    with open(os.path.join(GOLDEN_DIR, f"{model}.json")) as f:
        return json.load(f)

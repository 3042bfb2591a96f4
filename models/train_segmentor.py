"""Trains the learned segmentor's pair model and writes it as ONNX (numpy and onnx only).

    python3 models/train_segmentor.py [--sa6d target/release/sa6d] [--work DIR]

1. Generates the training scenes with `sa6d synth` (procedural objects only, seeds below, the
   number of clutter objects varied per seed) and the training rows with `sa6d segment-pairs`
   (the over-segmentation's adjacent pairs, labelled by the ground-truth instance masks, through
   every merge round the ground truth would take, colour shifted against depth by up to 2 px).
2. Holds out the last seed's rows, trains a two-layer perceptron (weighted cross-entropy, Adam,
   fixed seed) and prints the held-out figures.
3. Folds the input standardisation into the first layer and writes `models/segment_affinity.onnx`
   and `models/segment_affinity.json` (recipe, figures and golden rows for the Rust test).

The same command on any machine writes the same bytes: every random choice is seeded, and the
arithmetic is float64 numpy on one thread until the final float32 rounding.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from onnx_graph import GraphBuilder, save, tensor_info  # noqa: E402

FEATURES = 24
SEEDS = list(range(22201, 22213))
HELD_OUT = 1
HIDDEN = 32
EPOCHS = 60
BATCH = 512
LEARNING_RATE = 3e-3
WEIGHT_DECAY = 1e-4
TRAIN_SEED = 5


def run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def make_rows(sa6d: str, work: str, seeds: list[int], name: str) -> dict:
    datasets = []
    for k, seed in enumerate(seeds):
        out = os.path.join(work, f"scenes_{seed}")
        if not os.path.isfile(os.path.join(out, "synth_info.json")):
            run([sa6d, "synth", "--out", out, "--seed", str(seed), "--objects", "6", "--refs", "8",
                 "--tests", "20", "--distractors", str(4 + k % 6)])
        datasets.append(out)
    out = os.path.join(work, name)
    run([sa6d, "segment-pairs", "--dataset", *datasets, "--out", out, "--seed", str(seeds[0])])
    x = np.fromfile(os.path.join(out, "features.f32"), dtype="<f4").reshape(-1, FEATURES)
    y = np.fromfile(os.path.join(out, "same.u8"), dtype=np.uint8).astype(np.float64)
    w = np.fromfile(os.path.join(out, "weight.f32"), dtype="<f4").astype(np.float64)
    info = json.load(open(os.path.join(out, "info.json")))
    return {"x": x.astype(np.float64), "y": y, "w": w, "info": info}


def init(rng: np.random.Generator) -> list[np.ndarray]:
    def layer(i, o):
        return rng.normal(0.0, np.sqrt(2.0 / i), size=(i, o)), np.zeros(o)

    w1, b1 = layer(FEATURES, HIDDEN)
    w2, b2 = layer(HIDDEN, HIDDEN)
    w3, b3 = layer(HIDDEN, 1)
    return [w1, b1, w2, b2, w3, b3]


def forward(p: list[np.ndarray], x: np.ndarray):
    h1 = np.maximum(x @ p[0] + p[1], 0.0)
    h2 = np.maximum(h1 @ p[2] + p[3], 0.0)
    z = (h2 @ p[4] + p[5])[:, 0]
    return h1, h2, z


def sigmoid(z: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(z, -40, 40)))


def grads(p, x, y, w):
    h1, h2, z = forward(p, x)
    d = (sigmoid(z) - y) * w / w.sum()
    g5 = h2.T @ d[:, None]
    g6 = d.sum(keepdims=True)
    dh2 = (d[:, None] @ p[4].T) * (h2 > 0)
    g3 = h1.T @ dh2
    g4 = dh2.sum(0)
    dh1 = (dh2 @ p[2].T) * (h1 > 0)
    g1 = x.T @ dh1
    g2 = dh1.sum(0)
    return [g1, g2, g3, g4, g5, g6]


def auroc(score: np.ndarray, y: np.ndarray) -> float:
    order = np.argsort(score, kind="stable")
    ranks = np.empty(len(score))
    ranks[order] = np.arange(1, len(score) + 1)
    pos = y > 0.5
    n_pos, n_neg = pos.sum(), (~pos).sum()
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    return float((ranks[pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def train(x, y, w):
    rng = np.random.default_rng(TRAIN_SEED)
    p = init(rng)
    m = [np.zeros_like(a) for a in p]
    v = [np.zeros_like(a) for a in p]
    t = 0
    for epoch in range(EPOCHS):
        order = rng.permutation(len(y))
        for s in range(0, len(y), BATCH):
            idx = order[s:s + BATCH]
            g = grads(p, x[idx], y[idx], w[idx])
            t += 1
            for k in range(len(p)):
                g[k] = g[k] + WEIGHT_DECAY * p[k] * (k % 2 == 0)
                m[k] = 0.9 * m[k] + 0.1 * g[k]
                v[k] = 0.999 * v[k] + 0.001 * g[k] ** 2
                mh = m[k] / (1 - 0.9 ** t)
                vh = v[k] / (1 - 0.999 ** t)
                p[k] = p[k] - LEARNING_RATE * mh / (np.sqrt(vh) + 1e-8)
    return p


def figures(p, x, y, w) -> dict:
    prob = sigmoid(forward(p, x)[2])
    pred = prob >= 0.5
    truth = y > 0.5
    return {
        "rows": int(len(y)),
        "accuracy": float((pred == truth).mean()),
        "weighted_accuracy": float(((pred == truth) * w).sum() / w.sum()),
        "false_merge_share": float((pred & ~truth).sum() / max(1, (~truth).sum())),
        "missed_merge_share": float((~pred & truth).sum() / max(1, truth.sum())),
        "auroc": auroc(prob, y),
    }


def export(p, mean, std, path: str) -> str:
    # Standardisation folded into the first layer: ((x - mean) / std) W1 + b1 = x W1' + b1'.
    w1 = p[0] / std[:, None]
    b1 = p[1] - (mean / std) @ p[0]
    g = GraphBuilder("segment_affinity")
    h = g.op("MatMul", ["pairs", g.const("fc1.weight", w1.astype(np.float32))])
    h = g.op("Add", [h, g.const("fc1.bias", b1.astype(np.float32))])
    h = g.op("Relu", [h])
    h = g.op("MatMul", [h, g.const("fc2.weight", p[2].astype(np.float32))])
    h = g.op("Add", [h, g.const("fc2.bias", p[3].astype(np.float32))])
    h = g.op("Relu", [h])
    h = g.op("MatMul", [h, g.const("fc3.weight", p[4].astype(np.float32))])
    h = g.op("Add", [h, g.const("fc3.bias", p[5].astype(np.float32))])
    g.op("Sigmoid", [h], output="same")
    model = g.model(
        [tensor_info("pairs", ["n", FEATURES])],
        [tensor_info("same", ["n", 1])],
        "sa6d learned segmentor: probability that two adjacent regions are one object",
    )
    return save(model, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sa6d", default="target/release/sa6d", help="the sa6d binary")
    ap.add_argument("--work", default=".cache/train_segmentor", help="scratch folder for scenes and rows")
    ap.add_argument("--out", default=os.path.dirname(os.path.abspath(__file__)), help="where the model goes")
    args = ap.parse_args()
    os.makedirs(args.work, exist_ok=True)
    t0 = time.time()
    fit = make_rows(args.sa6d, args.work, SEEDS[:-HELD_OUT], "rows_train")
    held = make_rows(args.sa6d, args.work, SEEDS[-HELD_OUT:], "rows_held_out")
    t_data = time.time() - t0
    mean = fit["x"].mean(0)
    std = fit["x"].std(0) + 1e-6
    t1 = time.time()
    p = train((fit["x"] - mean) / std, fit["y"], fit["w"])
    t_train = time.time() - t1
    std_params = p
    fig_fit = figures(std_params, (fit["x"] - mean) / std, fit["y"], fit["w"])
    fig_held = figures(std_params, (held["x"] - mean) / std, held["y"], held["w"])
    onnx_path = os.path.join(args.out, "segment_affinity.onnx")
    sha = export(p, mean, std, onnx_path)
    golden_x = held["x"][:: max(1, len(held["y"]) // 8)][:8]
    golden_y = sigmoid(forward(p, (golden_x - mean) / std)[2])
    data_bytes = sum(
        os.path.getsize(os.path.join(args.work, d, f))
        for d in ("rows_train", "rows_held_out")
        for f in ("features.f32", "same.u8", "weight.f32")
    )
    record = {
        "command": "python3 models/train_segmentor.py",
        "seeds": SEEDS,
        "held_out_seeds": SEEDS[-HELD_OUT:],
        "recipe": "sa6d synth --objects 6 --refs 8 --tests 20 --distractors 4..9; sa6d segment-pairs",
        "mlp": [FEATURES, HIDDEN, HIDDEN, 1],
        "epochs": EPOCHS,
        "train_seed": TRAIN_SEED,
        "sha256": sha,
        "bytes": os.path.getsize(onnx_path),
        "training_rows": fit["info"],
        "held_out_rows": held["info"],
        "fit": fig_fit,
        "held_out": fig_held,
        "data_seconds": round(t_data, 1),
        "train_seconds": round(t_train, 1),
        "data_bytes": data_bytes,
        "golden": {"pairs": golden_x.astype(np.float32).tolist(), "same": golden_y.tolist()},
    }
    with open(os.path.join(args.out, "segment_affinity.json"), "w") as f:
        json.dump(record, f, indent=1)
        f.write("\n")
    print(f"data: {fit['info']['rows']} + {held['info']['rows']} rows from {fit['info']['frames']} + "
          f"{held['info']['frames']} frames, {data_bytes / 1e6:.1f} MB, {t_data:.0f} s")
    print(f"oracle grouping best-IoU (held out): {held['info']['oracle_best_iou_mean']:.3f}")
    print(f"training: {t_train:.0f} s; fit {json.dumps(fig_fit)}")
    print(f"held out: {json.dumps(fig_held)}")
    print(f"model: {onnx_path} ({os.path.getsize(onnx_path)} bytes, sha256 {sha[:16]}…)")


if __name__ == "__main__":
    main()

"""Trains the learned segmentor's pair model and writes it as ONNX (numpy and onnx only).

    python3 models/train_segmentor.py [--sa6d target/release/sa6d] [--work DIR]

1. Generates the training scenes with `sa6d synth` (procedural objects only, seeds below, the
   number of clutter objects varied per seed, a third of them stacked on others) and the training rows with `sa6d segment-pairs`
   (the over-segmentation's adjacent pairs, labelled by the ground-truth instance masks, through
   every merge round the ground truth would take, each frame with a random draw of real-camera
   artefacts: colour shifted against depth, depth lost at edges, disparity quantisation, smooth
   depth noise, colour gain, gamma and blur).
2. Holds out the last seed's rows and trains an ensemble of two-layer perceptrons (weighted
   cross-entropy, Adam, fixed seeds; the answer is their mean probability) on the inputs clipped
   to the training rows' 0.5-99.5 percentile range, so that a real frame's feature outside what
   generated scenes showed is read as the nearest value seen, not extrapolated. Prints the
   held-out figures.
3. Writes `models/segment_affinity.onnx` (clip, standardisation folded into the first layer, the
   members side by side as one wider network) and `models/segment_affinity.json` (recipe,
   figures and golden rows for the Rust test).

Every random choice is seeded (scenes, artefacts, initialisation, batches), and the arithmetic is
float64 numpy on one BLAS thread until the final float32 rounding.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time

# One BLAS thread: a multi-threaded matrix product may sum in another order on another machine.
os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["OMP_NUM_THREADS"] = "1"

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from onnx_graph import GraphBuilder, save, tensor_info  # noqa: E402

FEATURES = 26
SEEDS = list(range(22201, 22213))
# Share of clutter objects put on top of another (cans on boxes, boxes on boxes).
STACK_SHARE = 0.35
HELD_OUT = 1
HIDDEN = 32
ENSEMBLE = 5
CLIP_PERCENTILES = (0.5, 99.5)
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
            run([sa6d, "synth", "--out", out, "--seed", str(seed), "--objects", "8", "--refs", "6",
                 "--tests", "20", "--distractors", str(4 + k % 6), "--stack-share", str(STACK_SHARE)])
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


def train(x, y, w, seed):
    rng = np.random.default_rng(seed)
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


def predict(members, x) -> np.ndarray:
    return np.mean([sigmoid(forward(p, x)[2]) for p in members], axis=0)


def figures(members, x, y, w) -> dict:
    prob = predict(members, x)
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


def block_diagonal(blocks: list[np.ndarray]) -> np.ndarray:
    rows = sum(b.shape[0] for b in blocks)
    cols = sum(b.shape[1] for b in blocks)
    out = np.zeros((rows, cols))
    r = c = 0
    for b in blocks:
        out[r:r + b.shape[0], c:c + b.shape[1]] = b
        r, c = r + b.shape[0], c + b.shape[1]
    return out


def export(members, lo, hi, mean, std, path: str) -> str:
    # Standardisation folded into the first layer: ((x - mean) / std) W1 + b1 = x W1' + b1'.
    w1 = np.concatenate([p[0] / std[:, None] for p in members], axis=1)
    b1 = np.concatenate([p[1] - (mean / std) @ p[0] for p in members])
    w2 = block_diagonal([p[2] for p in members])
    b2 = np.concatenate([p[3] for p in members])
    w3 = block_diagonal([p[4] for p in members])
    b3 = np.concatenate([p[5] for p in members])
    g = GraphBuilder("segment_affinity")
    h = g.op("Max", ["pairs", g.const("clip.low", lo.astype(np.float32))])
    h = g.op("Min", [h, g.const("clip.high", hi.astype(np.float32))])
    h = g.op("MatMul", [h, g.const("fc1.weight", w1.astype(np.float32))])
    h = g.op("Add", [h, g.const("fc1.bias", b1.astype(np.float32))])
    h = g.op("Relu", [h])
    h = g.op("MatMul", [h, g.const("fc2.weight", w2.astype(np.float32))])
    h = g.op("Add", [h, g.const("fc2.bias", b2.astype(np.float32))])
    h = g.op("Relu", [h])
    h = g.op("MatMul", [h, g.const("fc3.weight", w3.astype(np.float32))])
    h = g.op("Add", [h, g.const("fc3.bias", b3.astype(np.float32))])
    h = g.op("Sigmoid", [h])
    g.op("ReduceMean", [h], output="same", axes=[1], keepdims=1)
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
    lo, hi = (np.percentile(fit["x"], q, axis=0) for q in CLIP_PERCENTILES)
    x_fit = np.clip(fit["x"], lo, hi)
    mean = x_fit.mean(0)
    std = x_fit.std(0) + 1e-6

    def prepare(x):
        return (np.clip(x, lo, hi) - mean) / std

    t1 = time.time()
    members = [train(prepare(fit["x"]), fit["y"], fit["w"], TRAIN_SEED + k) for k in range(ENSEMBLE)]
    t_train = time.time() - t1
    fig_fit = figures(members, prepare(fit["x"]), fit["y"], fit["w"])
    fig_held = figures(members, prepare(held["x"]), held["y"], held["w"])
    onnx_path = os.path.join(args.out, "segment_affinity.onnx")
    sha = export(members, lo, hi, mean, std, onnx_path)
    golden_x = held["x"][:: max(1, len(held["y"]) // 8)][:8]
    golden_y = predict(members, prepare(golden_x))
    data_bytes = sum(
        os.path.getsize(os.path.join(args.work, d, f))
        for d in ("rows_train", "rows_held_out")
        for f in ("features.f32", "same.u8", "weight.f32")
    )
    record = {
        "command": "python3 models/train_segmentor.py",
        "seeds": SEEDS,
        "held_out_seeds": SEEDS[-HELD_OUT:],
        "recipe": f"sa6d synth --objects 8 --refs 6 --tests 20 --distractors 4..9 --stack-share {STACK_SHARE}; sa6d segment-pairs",
        "mlp": [FEATURES, HIDDEN, HIDDEN, 1],
        "ensemble": ENSEMBLE,
        "clip_percentiles": list(CLIP_PERCENTILES),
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

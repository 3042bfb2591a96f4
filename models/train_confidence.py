"""Fits the answer confidence (numpy only) and prints it as the Rust constants it ships as.

    python3 models/train_confidence.py [--sa6d target/release/sa6d] [--work DIR] [--meshes DIR]

1. Generates the training scenes with `sa6d synth` (seeds and meshes below, six procedural
   objects each, two of them with clutter stacked on flat tops) and answers every test frame with
   `sa6d eval --detect-presence --out` (found-confidence floor off: every query gets its pose),
   which also asks for each
   object on as many frames that do not show it. Its `answers.csv` holds one row per found answer: whether the frame shows the
   object, whether the pose is right at ADD-0.1d, and the answer's confidence cues.
2. Holds out the last seed and fits a logistic regression of "right" (absent objects count as
   wrong) on the cues, standardised, with an L2 penalty, by Newton steps. Prints, for the rule
   the engine had before (`pose_confidence`'s formula) and the fit, on the held-out seed: AUROC
   over the present answers, and, at the threshold that keeps 95 % of the right answers, the
   shares of absent answers below it and of present answers kept.
3. Refits on every seed and prints the weights on the raw cues (standardisation folded in), the
   confidence below which a found answer is reported not present (the one that keeps 95 % of
   the right answers: a wrong pose of a present object is better reported not present too) and
   golden rows, to paste into `server/src/engine/confidence.rs`. The floor is set on the answers
   whose segment reached the object's presence threshold; below it an answer needs
   `BELOW_THRESHOLD_FLOOR` (a pose more likely right than wrong). Writes
   the same, with the recipe and figures, to `models/answer_confidence.json`.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys

os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["OMP_NUM_THREADS"] = "1"

import numpy as np  # noqa: E402

CUES = ["segment_cosine", "conf_seg", "pose_score", "depth_agreement", "silhouette_iou",
        "appearance", "rival_score", "support", "confirmed_share", "occluded_share", "turn_rival",
        "segment_margin"]
# (seed, meshes from --meshes, stacked-clutter share); the last is held out.
SETS = [
    (24101, ["obj_000007.ply", "obj_000009.ply"], 0.0),
    (24102, ["obj_000016.ply", "obj_000021.ply"], 0.0),
    (24103, ["obj_000001.ply", "obj_000014.ply"], 0.0),
    (24104, ["obj_000003.ply", "obj_000008.ply"], 0.35),
    (24105, ["obj_000021.ply", "obj_000002.ply"], 0.0),
    (24106, ["obj_000009.ply", "obj_000014.ply"], 0.35),
]
L2 = 1.0
KEEP_RIGHT = 0.95
# The found-confidence floor of an answer whose segment scored below the object's presence
# threshold (segment_margin < 0), as `engine::confidence` applies it.
BELOW_THRESHOLD_FLOOR = 0.5
MARGIN = CUES.index("segment_margin")


def run(cmd: list[str], log: str) -> None:
    print("+", " ".join(cmd), flush=True)
    with open(log, "w") as f:
        subprocess.run(cmd, check=True, stdout=f, stderr=subprocess.STDOUT)


def answers(sa6d: str, work: str, meshes: str, seed: int, mesh: list[str], stack: float):
    scenes = os.path.join(work, f"scenes_{seed}")
    if not os.path.isfile(os.path.join(scenes, "synth_info.json")):
        cmd = [sa6d, "synth", "--out", scenes, "--seed", str(seed), "--objects", "6", "--refs",
               "20", "--tests", "20"]
        if stack > 0:
            cmd += ["--stack-share", str(stack)]
        for m in mesh:
            cmd += ["--mesh", os.path.join(meshes, m)]
        run(cmd, scenes + ".log")
    out = os.path.join(work, f"eval_{seed}")
    path = os.path.join(out, "answers.csv")
    if not os.path.isfile(path):
        # Without the found-confidence floor: the rows are what the floor is set from.
        config = os.path.join(work, "no_floor.json")
        with open(config, "w") as f:
            json.dump({"query": {"min_found_confidence": 0.0}}, f)
        run([sa6d, "eval", "--dataset", scenes, "--refs", "20", "--detect-presence",
             "--engine-config", config, "--out", out], out + ".log")
    return read(path)


def read(path: str):
    rows = list(csv.DictReader(open(path)))
    x = np.array([[float(r[c]) for c in CUES] for r in rows], dtype=np.float64)
    present = np.array([r["present"] == "1" for r in rows])
    correct = np.array([r["correct"] == "1" for r in rows])
    return x, present, correct


def rule(x: np.ndarray) -> np.ndarray:
    """`pose_confidence` as the engine computed it before: the baseline."""
    seg, pose, rival = x[:, 0], x[:, 2], x[:, 6]
    agreement = np.sqrt(np.maximum(seg, 0) * np.maximum(pose, 0))
    return np.sqrt(agreement * np.clip(pose - rival, 0, 1))


def fit(x: np.ndarray, y: np.ndarray):
    mean, std = x.mean(0), x.std(0) + 1e-9
    z = np.hstack([(x - mean) / std, np.ones((len(x), 1))])
    w = np.zeros(z.shape[1])
    penalty = np.full(z.shape[1], L2)
    penalty[-1] = 0.0
    for _ in range(50):
        p = 1 / (1 + np.exp(-z @ w))
        g = z.T @ (p - y) + penalty * w
        h = (z * (p * (1 - p))[:, None]).T @ z + np.diag(penalty)
        step = np.linalg.solve(h, g)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    raw = w[:-1] / std
    return raw, w[-1] - float(raw @ mean)


def predict(raw, bias, x):
    return 1 / (1 + np.exp(-(x @ raw + bias)))


def auroc(score, y) -> float:
    pos, neg = score[y], score[~y]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    wins = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(wins / (len(pos) * len(neg)))


def floor_of(score, x, right) -> float:
    """The floor that keeps KEEP_RIGHT of the right answers whose segment passed its threshold."""
    return float(np.quantile(score[right & (x[:, MARGIN] >= 0)], 1 - KEEP_RIGHT))


def kept(score, x, floor) -> np.ndarray:
    """Answers the engine reports found: `floor`, or the stricter one below the threshold."""
    return np.where(x[:, MARGIN] < 0, score >= max(floor, BELOW_THRESHOLD_FLOOR), score >= floor)


def figures(score, x, present, correct) -> dict:
    found = kept(score, x, floor_of(score, x, present & correct))
    return {
        "auroc_present": round(auroc(score[present], correct[present]), 4),
        "absent_below_threshold": round(float((~found[~present]).mean()), 4),
        "present_kept": round(float(found[present].mean()), 4),
    }


def main() -> None:
    here = os.path.dirname(os.path.abspath(__file__))
    ap = argparse.ArgumentParser()
    ap.add_argument("--sa6d", default=os.path.join(here, "..", "target", "release", "sa6d"))
    ap.add_argument("--work", default=os.path.join(here, "..", ".cache", "train_confidence"))
    ap.add_argument("--meshes", default=os.path.join(here, "..", "..", "shared", "data",
                                                     "ycbv-real-dev", "models"))
    a = ap.parse_args()
    os.makedirs(a.work, exist_ok=True)
    data = [answers(a.sa6d, a.work, a.meshes, *s) for s in SETS]
    stack = lambda part: tuple(np.concatenate(v) for v in zip(*part))  # noqa: E731
    x, present, correct = stack(data[:-1])
    hx, hp, hc = data[-1]
    raw, bias = fit(x, (present & correct).astype(np.float64))
    held = {"rule": figures(rule(hx), hx, hp, hc), "fit": figures(predict(raw, bias, hx), hx, hp, hc)}
    ax, ap_, ac = stack(data)
    raw, bias = fit(ax, (ap_ & ac).astype(np.float64))
    threshold = floor_of(predict(raw, bias, ax), ax, ap_ & ac)
    golden = ax[:: max(1, len(ax) // 6)][:6]
    record = {
        "recipe": {"sets": SETS, "l2": L2, "cues": CUES,
                   "below_threshold_floor": BELOW_THRESHOLD_FLOOR},
        "rows": {"fit": int(len(x)), "held_out": int(len(hx)), "all": int(len(ax))},
        "held_out": held,
        "weights": raw.tolist(),
        "bias": float(bias),
        "min_found_confidence": threshold,
        "golden": {"cues": golden.tolist(), "confidence": predict(raw, bias, golden).tolist()},
    }
    with open(os.path.join(here, "answer_confidence.json"), "w") as f:
        json.dump(record, f, indent=1)
    print(f"rows: {len(x)} fit + {len(hx)} held out; {int(ap_.sum())} present, "
          f"{int((~ap_).sum())} absent")
    print(f"held out (seed {SETS[-1][0]}): {json.dumps(held)}")
    print("weights:", ", ".join(f"{c} {w:+.5f}" for c, w in zip(CUES, raw)), f"bias {bias:+.5f}")
    print(f"min found confidence (keeps {KEEP_RIGHT:.0%} of the right answers whose segment "
          f"passed its threshold): {threshold:.4f}; below the threshold: {BELOW_THRESHOLD_FLOOR}")


if __name__ == "__main__":
    sys.exit(main())

"""Check the exported ONNX models against the golden outputs in models/golden/ (no torch needed).

Needs numpy and onnxruntime (the cache venv has numpy + onnx only, so run it where onnxruntime is
installed, e.g. the throwaway venv of parity.py):

    python models/check_golden.py [--cache DIR]

The goldens hold torch-reference values for fixed synthetic inputs (see golden.py); this rebuilds
those inputs, runs onnxruntime on the cached models and compares every sampled value (abs
tolerance below) and each output's mean and std.  The Rust infer tests do the same through ort.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import onnxruntime as ort

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import golden  # noqa: E402

# Tolerances recommended for any consumer of the goldens (also in models/README.md).
SAMPLE_ABS_TOL = 1e-4
STAT_ABS_TOL = 1e-5


def check(model: str, cache: str) -> list[str]:
    doc = golden.read(model)
    sess = ort.InferenceSession(os.path.join(cache, doc["onnx"]), providers=["CPUExecutionProvider"])
    image = golden.INPUTS[model]["fn"]()
    names = list(doc["outputs"])
    results = dict(zip(names, sess.run(names, {"image": image})))
    failures = []
    for name, want in doc["outputs"].items():
        got = results[name]
        if list(got.shape) != want["shape"]:
            failures.append(f"{model}.{name}: shape {list(got.shape)} != {want['shape']}")
            continue
        worst = max(abs(float(got[tuple(s["index"])]) - s["value"]) for s in want["samples"])
        mean_err = abs(float(got.astype(np.float64).mean()) - want["mean"])
        std_err = abs(float(got.astype(np.float64).std()) - want["std"])
        print(f"{model}.{name}: max sample diff {worst:.3g}, mean diff {mean_err:.3g}, std diff {std_err:.3g}")
        if worst > SAMPLE_ABS_TOL:
            failures.append(f"{model}.{name}: a sampled value differs by {worst:.3g} > {SAMPLE_ABS_TOL}")
        if mean_err > STAT_ABS_TOL or std_err > STAT_ABS_TOL:
            failures.append(f"{model}.{name}: mean/std differ by {mean_err:.3g}/{std_err:.3g} > {STAT_ABS_TOL}")
    return failures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", default=os.environ.get("SA6D_CACHE_DIR", os.path.join(os.path.dirname(HERE), ".cache")))
    args = parser.parse_args()
    failures = check("xfeat", args.cache) + check("efficientnet_lite0", args.cache)
    for failure in failures:
        print("FAIL", failure, file=sys.stderr)
    print("golden:", "FAIL" if failures else "PASS")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

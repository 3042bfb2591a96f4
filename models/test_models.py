"""Unit tests of the torch-free converters (numpy + onnx only; runs in the cache venv):

    .cache/venv/bin/python -m unittest discover -s models -p 'test_*.py'

Tests needing the downloaded weights skip when $SA6D_CACHE_DIR (default .cache) lacks them.
"""

from __future__ import annotations

import io
import os
import pickle
import struct
import tempfile
import unittest
import zipfile

import numpy as np

import golden
from export_efficientnet_lite0 import same_pads
from onnx_graph import fold_batch_norm
from statedict import StateDictError, load_state_dict

HERE = os.path.dirname(os.path.abspath(__file__))
CACHE = os.environ.get("SA6D_CACHE_DIR", os.path.join(os.path.dirname(HERE), ".cache"))
XFEAT_WEIGHTS = os.path.join(CACHE, "weights", "xfeat.pt")
EFFNET_WEIGHTS = os.path.join(CACHE, "weights", "efficientnet-lite0-57934424.pth")


def zip_with_pickle(payload: bytes) -> str:
    handle = tempfile.NamedTemporaryFile(suffix=".pt", delete=False)
    with zipfile.ZipFile(handle, "w") as archive:
        archive.writestr("archive/data.pkl", payload)
    handle.close()
    return handle.name


class RestrictedUnpicklerTest(unittest.TestCase):
    def test_refuses_arbitrary_globals(self):
        class Evil:
            def __reduce__(self):
                return (os.system, ("echo should-not-run",))

        path = zip_with_pickle(pickle.dumps(Evil(), protocol=2))
        try:
            with self.assertRaisesRegex(StateDictError, "refusing to load global"):
                load_state_dict(path)
        finally:
            os.unlink(path)

    def test_rebuilds_a_strided_tensor_from_zip_records(self):
        # Written opcode by opcode, what torch.save({'w': t}) emits for a (2, 3) float tensor
        # with strides (1, 2) (a transposed view) over a 6-element storage.
        def text(s: str) -> bytes:
            return b"X" + struct.pack("<I", len(s)) + s.encode()

        payload = b"".join(
            [
                b"\x80\x02}",  # PROTO 2, EMPTY_DICT
                text("w"),
                b"ctorch._utils\n_rebuild_tensor_v2\n(",
                b"(" + text("storage") + b"ctorch\nFloatStorage\n" + text("0") + text("cpu") + b"K\x06tQ",
                b"K\x00(K\x02K\x03t(K\x01K\x02t\x89}tR",  # offset, size, stride, requires_grad, hooks
                b"s.",  # SETITEM, STOP
            ]
        )
        buf = io.BytesIO(payload)
        handle = tempfile.NamedTemporaryFile(suffix=".pt", delete=False)
        with zipfile.ZipFile(handle, "w") as archive:
            archive.writestr("archive/data.pkl", buf.getvalue())
            archive.writestr("archive/data/0", np.arange(6, dtype="<f4").tobytes())
        handle.close()
        try:
            sd = load_state_dict(handle.name)
        finally:
            os.unlink(handle.name)
        np.testing.assert_array_equal(sd["w"], np.arange(6, dtype=np.float32).reshape(3, 2).T)


class FoldingTest(unittest.TestCase):
    def test_folded_1x1_conv_equals_conv_then_batch_norm(self):
        rng = np.random.default_rng(7)
        w = rng.normal(size=(5, 4, 1, 1)).astype(np.float32)
        b = rng.normal(size=5).astype(np.float32)
        mean, var = rng.normal(size=5).astype(np.float32), rng.uniform(0.1, 2, size=5).astype(np.float32)
        gamma, beta = rng.normal(size=5).astype(np.float32), rng.normal(size=5).astype(np.float32)
        x = rng.normal(size=(4, 10)).astype(np.float64)
        y = w[:, :, 0, 0] @ x + b[:, None]
        expected = gamma[:, None] * (y - mean[:, None]) / np.sqrt(var[:, None] + 1e-3) + beta[:, None]
        fw, fb = fold_batch_norm(w, b, mean, var, gamma, beta, 1e-3)
        np.testing.assert_allclose(fw[:, :, 0, 0] @ x + fb[:, None], expected, rtol=1e-5, atol=1e-5)

    def test_tensorflow_same_padding_for_224(self):
        self.assertEqual(same_pads(224, 3, 2), (0, 0, 1, 1))
        self.assertEqual(same_pads(56, 5, 2), (1, 1, 2, 2))
        self.assertEqual(same_pads(14, 5, 1), (2, 2, 2, 2))


class GoldenInputTest(unittest.TestCase):
    def test_pattern_matches_the_documented_formula(self):
        x = golden.xfeat_input()
        self.assertEqual(x.shape, (1, 3, 480, 640))
        self.assertEqual(x[0, 2, 5, 11], np.float32((7 * 11 + 13 * 5 + 29 * 2) % 256) / np.float32(255))
        e = golden.effnet_input()
        self.assertEqual(e[0, 0, 0, 0], np.float32(-1.0))
        self.assertEqual(e[0, 1, 1, 1], (np.float32(49) / np.float32(255) - np.float32(0.5)) / np.float32(0.5))


@unittest.skipUnless(os.path.exists(XFEAT_WEIGHTS) and os.path.exists(EFFNET_WEIGHTS), "weights not in the cache")
class ExportTest(unittest.TestCase):
    def test_exports_are_byte_identical_twice(self):
        import export_efficientnet_lite0
        import export_xfeat

        for module, weights in ((export_xfeat, XFEAT_WEIGHTS), (export_efficientnet_lite0, EFFNET_WEIGHTS)):
            sd = load_state_dict(weights)
            first = module.build(sd).SerializeToString(deterministic=True)
            second = module.build(sd).SerializeToString(deterministic=True)
            self.assertEqual(first, second, module.__name__)

    def test_legacy_and_zip_formats_load_completely(self):
        self.assertEqual(len(load_state_dict(XFEAT_WEIGHTS)), 122)
        sd = load_state_dict(EFFNET_WEIGHTS)
        self.assertEqual(sd["_conv_stem.weight"].shape, (32, 3, 3, 3))
        self.assertEqual(sum(v.size for v in sd.values()), 4694073)


if __name__ == "__main__":
    unittest.main()

"""A small, deterministic helper for writing ONNX graphs with the ``onnx`` helper API.

Both exporters use it so that the files they write are byte-identical on every machine: node and
tensor names come from counters, initializers are stored in creation order, the opset and IR
version are fixed, and nothing time- or host-dependent goes into the model.
"""

from __future__ import annotations

import hashlib

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

# Fixed so the exported bytes (and their sha256 in manifest.json) never drift.
OPSET = 17
IR_VERSION = 8
PRODUCER = "sa6d-models"
PRODUCER_VERSION = "1"


def fold_batch_norm(
    weight: np.ndarray,
    bias: np.ndarray | None,
    mean: np.ndarray,
    var: np.ndarray,
    gamma: np.ndarray | None,
    beta: np.ndarray | None,
    eps: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Fold an inference-mode BatchNorm that follows a conv into that conv's weight and bias.

    BN(y) = gamma * (y - mean) / sqrt(var + eps) + beta with y = W x + b, so
    W' = W * s and b' = (b - mean) * s + beta with s = gamma / sqrt(var + eps).
    ``gamma``/``beta`` are None for ``affine=False`` batch norms.  The arithmetic is done in
    float64 with correctly rounded operations only, so the result is the same everywhere.
    """
    out_channels = weight.shape[0]
    gamma64 = np.ones(out_channels) if gamma is None else gamma.astype(np.float64)
    beta64 = np.zeros(out_channels) if beta is None else beta.astype(np.float64)
    bias64 = np.zeros(out_channels) if bias is None else bias.astype(np.float64)
    scale = gamma64 / np.sqrt(var.astype(np.float64) + eps)
    shape = (out_channels,) + (1,) * (weight.ndim - 1)
    folded_weight = weight.astype(np.float64) * scale.reshape(shape)
    folded_bias = (bias64 - mean.astype(np.float64)) * scale + beta64
    return folded_weight.astype(np.float32), folded_bias.astype(np.float32)


class GraphBuilder:
    """Accumulates nodes and initializers; every name it hands out is deterministic."""

    def __init__(self, name: str):
        self.name = name
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self._counts: dict[str, int] = {}

    def _fresh(self, hint: str) -> str:
        n = self._counts.get(hint, 0)
        self._counts[hint] = n + 1
        return f"{hint}_{n}"

    def const(self, hint: str, array: np.ndarray) -> str:
        """Add an initializer and return its name."""
        name = self._fresh(hint)
        self.initializers.append(numpy_helper.from_array(np.ascontiguousarray(array), name))
        return name

    def op(self, op_type: str, inputs: list[str], hint: str | None = None, output: str | None = None, **attrs) -> str:
        """Add one node with a single output and return the output's name."""
        node_name = self._fresh(hint or op_type.lower())
        out = output or node_name
        self.nodes.append(helper.make_node(op_type, inputs, [out], name=node_name, **attrs))
        return out

    def conv(
        self,
        x: str,
        hint: str,
        weight: np.ndarray,
        bias: np.ndarray,
        stride: int = 1,
        pads: tuple[int, int, int, int] = (0, 0, 0, 0),
        group: int = 1,
        output: str | None = None,
    ) -> str:
        """A 2-D convolution; ``pads`` is (top, left, bottom, right) as ONNX orders them."""
        w = self.const(f"{hint}.weight", weight.astype(np.float32))
        b = self.const(f"{hint}.bias", bias.astype(np.float32))
        kh, kw = weight.shape[2], weight.shape[3]
        return self.op(
            "Conv",
            [x, w, b],
            hint=hint,
            output=output,
            kernel_shape=[kh, kw],
            strides=[stride, stride],
            pads=list(pads),
            group=group,
        )

    def model(self, inputs: list[onnx.ValueInfoProto], outputs: list[onnx.ValueInfoProto], doc: str) -> onnx.ModelProto:
        """Assemble, check and return the model."""
        graph = helper.make_graph(self.nodes, self.name, inputs, outputs, initializer=self.initializers)
        model = helper.make_model(
            graph,
            opset_imports=[helper.make_opsetid("", OPSET)],
            producer_name=PRODUCER,
            producer_version=PRODUCER_VERSION,
            doc_string=doc,
        )
        model.ir_version = IR_VERSION
        onnx.checker.check_model(model, full_check=True)
        return model


def tensor_info(name: str, dims: list) -> onnx.ValueInfoProto:
    """A float32 graph input/output; string dims are symbolic (dynamic)."""
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, dims)


def save(model: onnx.ModelProto, path: str) -> str:
    """Write the model deterministically and return the sha256 of the bytes written."""
    data = model.SerializeToString(deterministic=True)
    with open(path, "wb") as f:
        f.write(data)
    return hashlib.sha256(data).hexdigest()

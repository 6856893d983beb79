"""A small builder for hand-made ONNX graphs with random weights, shared by the tiny
tower generators (make-tiny-text-tower.py, make-tiny-image-tower.py)."""
import numpy as np
from onnx import helper, numpy_helper


class Graph:
    def __init__(self, rng):
        self.rng = rng
        self.nodes, self.inits = [], []
        self.count = 0

    def name(self, prefix):
        self.count += 1
        return f"{prefix}_{self.count}"

    def weight(self, prefix, shape, std=None, value=None):
        if value is None:
            value = self.rng.normal(0.0, std, size=shape).astype(np.float32)
        n = self.name(prefix)
        self.inits.append(numpy_helper.from_array(np.asarray(value, dtype=np.float32), n))
        return n

    def const_i64(self, prefix, value):
        n = self.name(prefix)
        self.inits.append(numpy_helper.from_array(np.asarray(value, dtype=np.int64), n))
        return n

    def op(self, op_type, inputs, **attrs):
        out = self.name(op_type.lower())
        self.nodes.append(helper.make_node(op_type, inputs, [out], **attrs))
        return out

    def linear(self, x, n_in, n_out, std):
        w = self.weight("w", (n_in, n_out), std)
        b = self.weight("b", (n_out,), 0.02)
        return self.op("Add", [self.op("MatMul", [x, w]), b])

    def layer_norm(self, x, width):
        gamma = self.weight("ln_g", (width,), value=1.0 + self.rng.normal(0, 0.05, width))
        beta = self.weight("ln_b", (width,), value=self.rng.normal(0, 0.05, width))
        return self.op("LayerNormalization", [x, gamma, beta], axis=-1, epsilon=1e-6)

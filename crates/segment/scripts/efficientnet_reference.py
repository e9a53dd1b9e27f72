#!/usr/bin/env python3
"""Reference activations of EfficientNet-Lite0 computed from the raw checkpoint with NumPy only (no torch).

Independent of matfusion's Rust import: it reads the legacy torch.save pickle with Python's own pickle module,
keeps batch normalisation unfolded, pads as TensorFlow's "SAME", and writes, for a fixed input, the outputs of the
stem, of block 4 (stride 8), block 10 (stride 16) and of the head as float32 .npy files into OUT_DIR.

    efficientnet_reference.py CHECKPOINT.pth OUT_DIR [SIZE]

The input is x[c, y, x] = 127 + 120 * sin(0.37 * x + 0.23 * y + 1.1 * c) (RGB, 0-255), normalised (x - 127) / 128.
"""
import collections
import pickle
import struct
import sys

import numpy as np

STAGES = [(1, 3, 1, 1, 16), (2, 3, 2, 6, 24), (2, 5, 2, 6, 40), (3, 3, 2, 6, 80), (3, 5, 1, 6, 112),
          (4, 5, 2, 6, 192), (1, 3, 1, 6, 320)]


def load_state_dict(path):
    f = open(path, "rb")
    refs = {}

    class Unpickler(pickle.Unpickler):
        def find_class(self, module, name):
            if name == "OrderedDict":
                return collections.OrderedDict
            if name == "_rebuild_tensor_v2":
                return lambda storage, offset, size, stride, *rest: ("tensor", storage, offset, size, stride)
            return lambda *args: (module, name)

        def persistent_load(self, pid):
            return pid[2]  # storage key

    for _ in range(3):
        Unpickler(f).load()
    state = Unpickler(f).load()
    keys = Unpickler(f).load()
    sizes = {v[1]: (4 if "num_batches" not in k else 8) for k, v in state.items()}
    storages = {}
    for key in keys:
        (count,) = struct.unpack("<q", f.read(8))
        data = f.read(count * sizes.get(key, 4))
        storages[key] = data
    out = {}
    for name, (_, key, offset, size, stride) in state.items():
        if "num_batches" in name:
            continue
        flat = np.frombuffer(storages[key], dtype="<f4")
        out[name] = np.lib.stride_tricks.as_strided(flat[offset:], shape=size,
                                                    strides=[4 * s for s in stride]).copy()
    return out


def same_pad(x, k, s):
    h, w = x.shape[1:]
    def pads(n):
        out = -(-n // s)
        total = max((out - 1) * s + k - n, 0)
        return total // 2, total - total // 2
    (t, b), (l, r) = pads(h), pads(w)
    return np.pad(x, ((0, 0), (t, b), (l, r)))


def conv(x, w, s, groups=1):
    """x [C, H, W], w [O, C/groups, k, k] with groups 1 or C (depthwise), TF SAME padding."""
    k = w.shape[2]
    x = same_pad(x, k, s)
    c, h, wd = x.shape
    oh, ow = (h - k) // s + 1, (wd - k) // s + 1
    o = w.shape[0]
    out = np.zeros((o, oh, ow), np.float64)
    for dy in range(k):
        for dx in range(k):
            patch = x[:, dy:dy + s * (oh - 1) + 1:s, dx:dx + s * (ow - 1) + 1:s]
            if groups == 1:
                out += np.einsum("oc,chw->ohw", w[:, :, dy, dx], patch)
            else:  # depthwise: one input channel per output channel
                out += w[:, 0, dy, dx][:, None, None] * patch
    return out


def bn(x, sd, name):
    g, b, m, v = (sd[f"{name}.{f}"] for f in ("weight", "bias", "running_mean", "running_var"))
    return (x - m[:, None, None]) / np.sqrt(v[:, None, None] + 1e-3) * g[:, None, None] + b[:, None, None]


def relu6(x):
    return np.clip(x, 0, 6)


def main():
    path, out_dir = sys.argv[1], sys.argv[2]
    size = int(sys.argv[3]) if len(sys.argv) > 3 else 64
    sd = load_state_dict(path)
    c, y, x = np.meshgrid(np.arange(3), np.arange(size), np.arange(size), indexing="ij")
    rgb = 127 + 120 * np.sin(0.37 * x + 0.23 * y + 1.1 * c)
    h = relu6(bn(conv((rgb - 127) / 128, sd["_conv_stem.weight"], 2), sd, "_bn0"))
    outputs = {"stem": h}
    i, in_ch = 0, 32
    for repeats, k, stride, e, out_ch in STAGES:
        for r in range(repeats):
            p = f"_blocks.{i}"
            s = stride if r == 0 else 1
            t = h
            if e != 1:
                t = relu6(bn(conv(t, sd[f"{p}._expand_conv.weight"], 1), sd, f"{p}._bn0"))
            t = relu6(bn(conv(t, sd[f"{p}._depthwise_conv.weight"], s, groups=t.shape[0]), sd, f"{p}._bn1"))
            t = bn(conv(t, sd[f"{p}._project_conv.weight"], 1), sd, f"{p}._bn2")
            h = t + h if s == 1 and in_ch == out_ch else t
            if i in (4, 10):
                outputs[f"block{i}"] = h
            i, in_ch = i + 1, out_ch
    outputs["head"] = relu6(bn(conv(h, sd["_conv_head.weight"], 1), sd, "_bn1"))
    for name, value in outputs.items():
        np.save(f"{out_dir}/{name}.npy", value.astype(np.float32))
        print(name, value.shape, float(np.abs(value).mean()))


if __name__ == "__main__":
    main()

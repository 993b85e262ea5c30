"""Exported policies read and run in numpy, for the analysis tools (tools/quantization-error,
tools/policy-distance); the runtime is ilq-core, this is a reference."""
import json
from pathlib import Path

import numpy as np

DTYPES = {"F32": np.float32, "I8": np.int8, "BF16": np.uint16}


def load(path, quantized=False):
    """(tensors, metadata) of a policy file; with `quantized`, an `ilq-policy/2` file's kernels
    as the f32 values they stand for (int8: code * its column's scale; bf16: the upper half of an
    f32), else only f32 files are read."""
    raw = open(path, "rb").read()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8:8 + n])
    meta = header.pop("__metadata__")
    if not quantized and any(v["dtype"] != "F32" for v in header.values()):
        raise ValueError(f"{path}: expected an f32 policy (ilq-policy/1)")
    tensors = {k: np.frombuffer(raw[8 + n + v["data_offsets"][0]:8 + n + v["data_offsets"][1]], DTYPES[v["dtype"]]).reshape(v["shape"])
               for k, v in header.items()}
    for k in [k for k, v in tensors.items() if v.dtype == np.int8]:
        tensors[k] = tensors[k].astype(np.float32) * tensors.pop(f"{k}_scale")
    for k in [k for k, v in tensors.items() if v.dtype == np.uint16]:
        tensors[k] = (tensors[k].astype(np.uint32) << 16).view(np.float32)
    return tensors, meta


def actions(tensors, meta, obs, kernel=None):
    """The deterministic actions at `obs` [N, obs_dim]; `kernel` rewrites every kernel after the
    first (how a weight format rounds it)."""
    x = (obs - tensors["obs_mean"]) / tensors["obs_std"] if "obs_mean" in tensors else obs
    n = int(meta["layers"])
    for i in range(n):
        k = tensors[f"layers.{i}.kernel"]
        x = x @ (kernel(k) if kernel and i > 0 else k) + tensors[f"layers.{i}.bias"]
        x = np.maximum(x, 0) if i < n - 1 else x
    return np.tanh(x[:, :int(meta["act_dim"])])


def dataset_for(policy, env, data="data"):
    """The D4RL file a policy is measured on: DATA/<policy name>-v2.hdf5 (its own task), else the
    first DATA/<env>-*-v2.hdf5, else None."""
    own = Path(data) / f"{Path(policy).stem}-v2.hdf5"
    found = own if own.exists() else next(iter(sorted(Path(data).glob(f"{env}-*-v2.hdf5"))), None)
    return None if found is None else str(found)

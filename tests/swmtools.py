"""stable-worldmodel (swm) 0.1.1 for the interop tests: import it if it is installed, else skip.

swm is installed without its dependencies (see docs/pusht.md): its metadata requires torchvision, and PyPI's
torchvision wheel is a CUDA build that does not import against the CPU torch. swm imports torchvision in one place
(``policy.py``: ``from torchvision import tv_tensors``) that nothing on its data path uses, so ``import_swm`` puts a
stand-in module there only while swm is imported, and removes it again (transformers probes
``find_spec("torchvision")`` and must see "not installed").
"""

from __future__ import annotations

import importlib.util
import sys
import types

import pytest

SKIP_REASON = (
    "stable-worldmodel is not installed (pip install --no-deps stable-worldmodel==0.1.1, plus loguru einops "
    "tabulate rich typer 'lancedb>=0.30' 'pylance>=4.0' pyarrow imageio)"
)


def import_swm():
    """The ``stable_worldmodel`` module; ``pytest.skip`` when it is not installed."""
    if "stable_worldmodel" in sys.modules:
        return sys.modules["stable_worldmodel"]
    if importlib.util.find_spec("stable_worldmodel") is None:
        pytest.skip(SKIP_REASON)
    stub = False
    try:
        import torchvision  # noqa: F401
    except Exception:  # noqa: BLE001 - not installed, or the CUDA wheel ("operator torchvision::nms does not exist")
        for k in [k for k in sys.modules if k == "torchvision" or k.startswith("torchvision.")]:
            del sys.modules[k]
        tv, tvt = types.ModuleType("torchvision"), types.ModuleType("torchvision.tv_tensors")
        tvt.Image = lambda x, *a, **k: x
        tv.tv_tensors = tvt
        sys.modules["torchvision"], sys.modules["torchvision.tv_tensors"] = tv, tvt
        stub = True
    try:
        import stable_worldmodel
    finally:
        if stub:
            del sys.modules["torchvision"], sys.modules["torchvision.tv_tensors"]
    return stable_worldmodel


def close(dataset) -> None:
    """Close the file an swm ``HDF5Dataset`` keeps open (SWMR): h5py refuses a second, non-SWMR handle on the
    same file in the same process while it is open."""
    f = getattr(dataset, "h5_file", None)
    if f is not None:
        f.close()
        dataset.h5_file = None

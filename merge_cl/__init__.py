"""OpenCL kernels that align exposure brackets (MTB) and merge them into radiance maps.

Arrays in, arrays out: nothing here knows about cameras, files or databases.

The names below are loaded on first use (PEP 562 module ``__getattr__``): importing one submodule, such as
:mod:`merge_cl.context` for the device choice, does not load pyopencl's kernels' modules and their OpenCV
and numpy work for a command that never aligns or merges.
"""

from __future__ import annotations

import importlib

#: Name -> submodule. ``merge_cl.align`` and ``merge_cl.merge`` are the submodules (their functions of the
#: same names are ``merge_cl.align.align`` and ``merge_cl.merge.merge``).
_EXPORTS = {"AlignResult": "align", "align_mtb": "align", "MergeResult": "merge", "merge_debevec": "merge"}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> object:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'merge_cl' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value

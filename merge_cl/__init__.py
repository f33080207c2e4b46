"""OpenCL kernels that align exposure brackets (MTB) and merge them into radiance maps.

Arrays in, arrays out: nothing here knows about cameras, files or databases.
"""

from .align import AlignResult, align, align_mtb
from .merge import MergeResult, merge, merge_debevec

__all__ = ["AlignResult", "MergeResult", "align", "align_mtb", "merge", "merge_debevec"]

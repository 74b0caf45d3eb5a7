"""The database index: its interface, building in resumable shards, search, HNSW/faiss backends, Ray.

The interface other rooms use is imported here; backends (``hnsw``, ``faiss_ivf``) and the
Ray engine load lazily by name (``base.BACKENDS`` / ``base.ENGINES``).
"""

from .base import BACKENDS, AnnIndex, check_backend_options
from .build import BuildSummary, build_index
from .store import ImageIndex, check_search_options, load_index

__all__ = [
    "BACKENDS",
    "AnnIndex",
    "BuildSummary",
    "ImageIndex",
    "build_index",
    "check_backend_options",
    "check_search_options",
    "load_index",
]

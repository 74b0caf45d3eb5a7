"""Queries to answers: collecting query images, the Localizer, and the batch driver with its run files."""

from .localizer import Localizer
from .options import RunOptions
from .queries import QueryItem, resolve_inputs
from .run import run_queries

__all__ = [
    "Localizer",
    "QueryItem",
    "RunOptions",
    "resolve_inputs",
    "run_queries",
]

"""Queries to answers: collecting query images, the Localizer, and the batch driver with its run files."""

from .bag_queries import bag_items, pose_messages
from .localizer import Localizer
from .options import RunOptions
from .queries import QueryItem, resolve_inputs
from .realtime import ReplayReport, replay
from .run import run_queries

__all__ = [
    "Localizer",
    "QueryItem",
    "ReplayReport",
    "RunOptions",
    "bag_items",
    "pose_messages",
    "replay",
    "resolve_inputs",
    "run_queries",
]

"""The sequence model's settings (:class:`SequenceParams`), shared by the filter
(:mod:`.hmm`), the charts (:mod:`.graph`) and the fallback (:mod:`.runner`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: how a sequence is localized
MODES = ("online", "offline")


@dataclass(frozen=True)
class SequenceParams:
    """The sequence model's settings (see :mod:`.hmm`); lengths in database spacings."""

    #: database candidates per frame taken from the index
    topk: int = 50
    #: emission ``exp(score / (temperature * spread))``, spread = the standard deviation of the
    #: frame's top-K scores (so one setting fits whitened and plain descriptors alike)
    temperature: float = 2.0
    #: the fastest motion, in database spacings per frame
    max_step: float = 4.0
    #: speed bins per direction, from ``max_step`` down by factors of sqrt(2)
    speeds: int = 9
    #: position noise per frame (spacings)
    sigma: float = 0.5
    #: posed databases: extra position noise in proportion to the speed (a metric speed lies
    #: between two bins)
    speed_noise: float = 0.2
    #: per frame: chance that the speed moves to a neighbouring bin / reverses direction
    speed_change: float = 0.005
    reverse: float = 1e-3
    #: per frame: chance that a moving camera stops, and that a stopped one stays stopped
    stop: float = 0.01
    stay: float = 0.8
    #: per frame: chance of a jump anywhere in the database
    jump: float = 1e-3
    #: share of the "elsewhere" mass whose newborn states keep the pace the sequence showed
    #: when it was last on the database (the rest starts with any motion)
    pace_memory: float = 0.8
    #: a newborn state takes the motions with at least this share of the newborn distribution
    #: (the most likely one always): once the sequence has shown a pace, its few speed bins,
    #: not all of them (the any-motion part gives each bin 0.011): newborn states were half
    #: of a step's cost
    born_min: float = 0.03
    #: posed databases: largest heading change (degrees) between a state and its successor
    max_turn: float = 45.0
    #: support kept per frame: tracked states and newborn states
    max_states: int = 256
    newborn: int = 56
    #: fallback (:mod:`.runner`): frames over which the sequence answer must be confirmed
    #: by retrieval (within ``agree`` spacings of one of the frame's top-10), and the share of
    #: them needed online and offline; below it the single-image answer stands
    window: int = 10
    confirm_online: float = 0.9
    confirm_offline: float = 0.7
    agree: float = 1.5
    #: candidates that can confirm, and how near (spacings) a candidate must be for the answer
    #: to move to it (the best-scoring one)
    confirm_top: int = 10
    snap: float = 0.5
    #: the sequence's answer may score at most this many spreads (of the frame's top-K scores)
    #: below the single-image top-1
    max_deficit: float = 3.0
    #: the same with a rig (its observation's support is a mean over the cameras)
    rig_max_deficit: float = 0.75
    #: posed databases: the least probability with which the sequence's answer may override
    #: retrieval (its posterior is spread over the many images of a place)
    min_posterior: float = 0.3
    #: online: a moving track's answer may stay on one image for at most this many times the
    #: frames its speed needs to cross one spacing (3 frames at least); longer, a hub holds it
    #: and the single-image answer stands (0: off)
    held_frames: float = 2.0
    #: online: a track at most ``pace_speed`` spacings per frame whose stream's fall (its frames'
    #: similarity at a lag of 1 minus that at lags 4-10) is under ``pace_ratio`` of the fall the
    #: database's images show at that speed is a hub holding the track, not the camera's motion,
    #: and the single-image answer stands (:mod:`.pace`; 0: off)
    pace_ratio: float = 0.2
    pace_speed: float = 1.0
    #: retrieval's hubs (images retrieved strongly in many frames, wherever the walk is) are
    #: discounted (:mod:`.hubs`): an image's score above each frame's K-th, in that frame's
    #: spreads, summed over the frames (online the frames so far) with ``hub_decay`` per frame,
    #: lowers its score by ``hub_weight`` spreads per unit beyond ``hub_free`` (0: off)
    hub_weight: float = 0.06
    hub_free: float = 6.0
    hub_decay: float = 0.9
    #: offline: the frames within this many frames of a frame are left out of its hub sum (they
    #: are where a place the walk passes is seen); the frames on both sides beyond them count
    hub_gap: int = 4
    #: a frame whose descriptor has at least this cosine with the previous frame's is a wait
    #: (the camera did not move): the belief carries over (1: off)
    repeat_cos: float = 0.998
    #: offline: the sequence's answer must score at least this many spreads higher in its own
    #: frame than in the median of the frames more than ``contrast_gap`` frames and at most
    #: ``contrast_horizon`` moving frames away (each in its frame's units; measured where at least
    #: ``contrast_min`` frames are that far); an image that matches every frame a little is a
    #: hub, and the single-image answer stands (-inf: off)
    contrast: float = 0.5
    contrast_gap: int = 3
    contrast_min: int = 3
    contrast_horizon: int = 100

    def __post_init__(self) -> None:
        checks = {
            "topk": self.topk >= 1,
            "temperature": _finite(self.temperature) and self.temperature > 0,
            "max_step": _finite(self.max_step) and 0 < self.max_step <= 1000,
            "speeds": 1 <= self.speeds <= 32,
            "sigma": _finite(self.sigma) and self.sigma > 0,
            "speed_noise": _finite(self.speed_noise) and 0 <= self.speed_noise < 1,
            "speed_change": 0 <= self.speed_change < 0.5,
            "reverse": 0 <= self.reverse < 0.5,
            "stop": 0 <= self.stop < 1,
            "stay": 0 <= self.stay < 1,
            "jump": 0 < self.jump < 1,
            "pace_memory": 0 <= self.pace_memory < 1,
            "born_min": _finite(self.born_min) and 0 <= self.born_min < 1,
            "max_turn": 0 < self.max_turn <= 180,
            "max_states": self.max_states >= 1,
            "newborn": self.newborn >= 1,
            "window": self.window >= 1,
            "confirm_online": 0 <= self.confirm_online <= 1,
            "confirm_offline": 0 <= self.confirm_offline <= 1,
            "agree": _finite(self.agree) and self.agree > 0,
            "confirm_top": self.confirm_top >= 1,
            "snap": _finite(self.snap) and self.snap >= 0,
            "max_deficit": self.max_deficit > 0,
            "rig_max_deficit": self.rig_max_deficit > 0,
            "min_posterior": 0 <= self.min_posterior < 1,
            "held_frames": _finite(self.held_frames) and self.held_frames >= 0,
            "pace_ratio": _finite(self.pace_ratio) and 0 <= self.pace_ratio <= 1,
            "pace_speed": _finite(self.pace_speed) and self.pace_speed > 0,
            "hub_weight": _finite(self.hub_weight) and self.hub_weight >= 0,
            "hub_free": _finite(self.hub_free) and self.hub_free >= 0,
            "hub_decay": _finite(self.hub_decay) and 0 < self.hub_decay < 1,
            "hub_gap": self.hub_gap >= 0,
            "repeat_cos": _finite(self.repeat_cos) and 0 < self.repeat_cos <= 1,
            "contrast": not math.isnan(self.contrast) and self.contrast < math.inf,
            "contrast_gap": self.contrast_gap >= 0,
            "contrast_min": self.contrast_min >= 1,
            "contrast_horizon": self.contrast_horizon > self.contrast_gap,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(
                f"invalid sequence setting(s): {', '.join(f'{k}={getattr(self, k)}' for k in bad)}"
            )

    @property
    def velocities(self) -> np.ndarray:
        """The signed speed bins (spacings per frame), ascending: backward then forward."""
        s = self.max_step * 2.0 ** (-np.arange(self.speeds)[::-1] / 2)
        return np.concatenate([-s[::-1], s])


def _finite(x: float) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)

"""Data-parallel training under ``torchrun`` (torch.distributed): who this process is, and the
few collectives training needs.

``torchrun`` sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``LOCAL_WORLD_SIZE`` and the
rendezvous address; :func:`from_env` joins the process group (``gloo`` on CPU, ``nccl`` on
CUDA) when they are present and returns a single-process :class:`Dist` otherwise, so the
training code runs the same way with or without ``torchrun``. Objects travel through
``all_gather_object`` / ``broadcast_object_list`` (pickled by torch.distributed between
processes of one training run, never read from disk).
"""

from __future__ import annotations

import ipaddress
import os
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import torch
import torch.distributed as tdist

from nightloc.runtime.core.errors import NightlocError

T = TypeVar("T")


@dataclass(frozen=True)
class Dist:
    """This process's place in the run (a single process: rank 0 of 1)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    local_world: int = 1
    backend: str = ""

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def part(self, items: Sequence[T]) -> list[T]:
        """This rank's share of ``items`` (every ``world``-th, from ``rank``)."""
        return list(items[self.rank :: self.world])

    def all_gather(self, obj: Any) -> list[Any]:
        """Every rank's ``obj``, in rank order."""
        if not self.enabled:
            return [obj]
        out: list[Any] = [None] * self.world
        tdist.all_gather_object(out, obj)
        return out

    def broadcast(self, obj: Any) -> Any:
        """Rank 0's ``obj`` on every rank."""
        if not self.enabled:
            return obj
        box = [obj if self.is_main else None]
        tdist.broadcast_object_list(box, src=0)
        return box[0]

    def barrier(self) -> None:
        if self.enabled:
            tdist.barrier()

    def check_same(self, module: torch.nn.Module, what: str) -> None:
        """NightlocError when the ranks' copies of ``module`` differ (a fingerprint per rank)."""
        if not self.enabled:
            return
        with torch.no_grad():
            fp = [float(t.double().sum()) for t in module.state_dict().values() if t.is_floating_point()]
        prints = self.all_gather(fp)
        bad = [r for r, other in enumerate(prints) if other != prints[0]]
        if bad:
            raise NightlocError(f"{what}: the weights of rank(s) {bad} differ from rank 0's (ranks diverged)")

    def threads(self) -> int:
        """CPU threads of this process: the machine's cores shared by the processes on it."""
        return max(1, (os.cpu_count() or 1) // self.local_world)


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return False


def _gloo_interface() -> None:
    """gloo binds to the address the host name resolves to. When that is loopback (127.0.1.1
    in many images) a single-node run must use ``lo``, and a multi-node run cannot work:
    say which interface to name instead of hanging at the first collective."""
    if "GLOO_SOCKET_IFNAME" in os.environ:
        return
    if not _is_loopback(socket.gethostname()):
        return
    master = os.environ.get("MASTER_ADDR", "127.0.0.1")
    if _is_loopback(master):
        os.environ["GLOO_SOCKET_IFNAME"] = "lo"
        return
    raise NightlocError(
        f"host name {socket.gethostname()!r} resolves to a loopback address, so gloo cannot reach "
        f"MASTER_ADDR {master}: set GLOO_SOCKET_IFNAME to the network interface that reaches it "
        "(see `ip addr`)"
    )


def from_env(device_type: str) -> Dist:
    """Join the process group that ``torchrun`` describes in the environment (else one process).

    ``device_type`` is ``cpu`` (gloo) or ``cuda`` (nccl; each process takes GPU ``LOCAL_RANK``).
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    backend = "nccl" if device_type == "cuda" else "gloo"
    if not tdist.is_initialized():
        if backend == "gloo":
            _gloo_interface()
        else:
            torch.cuda.set_device(local_rank)
        tdist.init_process_group(backend=backend)
    return Dist(rank, world, local_rank, local_world, backend)


def shutdown(d: Dist) -> None:
    """Leave the process group (after the last collective)."""
    if d.enabled and tdist.is_initialized():
        tdist.destroy_process_group()

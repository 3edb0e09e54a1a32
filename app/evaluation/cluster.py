"""Sweeps on a Dask cluster: the evaluations' independent tasks (a throw, a flight, a fit)
mapped over worker processes, results back in task order.

``--workers N`` starts a ``distributed.LocalCluster`` of N single-threaded worker processes
for the run; ``--scheduler ADDRESS`` uses a cluster that is already running (``dask
scheduler`` and ``dask worker ADDRESS`` started by hand or by a batch system); neither runs
the tasks one after another in this process. Every task carries its own seed, so results do
not depend on how many workers there are or which one ran what. Each worker loads the
compiled kernels once when it starts (a plugin), not in every task.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Iterable, Sequence
from typing import Any, TypeVar

import numpy as np
from tqdm import tqdm

from core.errors import JugglerError

T = TypeVar("T")
R = TypeVar("R")


class ClusterError(JugglerError, RuntimeError):
    """The cluster could not be started or reached; the message says which and why."""


def add_cluster_arguments(p: argparse.ArgumentParser) -> None:
    """``--workers N | --scheduler ADDRESS`` for a command that sweeps."""
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--workers",
        type=_workers,
        metavar="N",
        help="run the tasks on a local Dask cluster of N worker processes",
    )
    g.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run the tasks on an existing Dask cluster, e.g. tcp://10.0.0.5:8786",
    )


def _workers(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if not 1 <= n <= 256:
        raise argparse.ArgumentTypeError(f"must be within 1..256, got {n}")
    return n


def task_seed(seed: int, index: int) -> int:
    """The seed of task ``index`` of a run seeded ``seed``: independent streams per task,
    the same whatever else runs (``numpy.random.SeedSequence`` spawn keys)."""
    ss = np.random.SeedSequence(entropy=int(seed), spawn_key=(int(index),))
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def warm_kernels() -> None:
    """Load (or compile, on a fresh checkout) every numba kernel a task uses: a short
    closed-loop throw in the batch simulation, both predictors, a batch fit."""
    from app.batch import BatchSim
    from core.physics import FlightModel
    from core.prediction import fit_flight, make_predictor
    from core.settings import Settings

    settings = Settings()
    sim = BatchSim(settings, seed=0)
    try:
        sim.loop.arm(0.0)
        sim.run_until(0.1)
        sim.throw()
        sim.run_until(0.6)
    finally:
        sim.close()
    t = np.arange(12) / 60.0
    p = np.stack([2.8 - 3.0 * t, 0.0 * t, 1.3 + 2.0 * t - 4.905 * t * t], axis=1)
    for kind in ("linear", "ukf"):
        pred = make_predictor(kind, settings)
        for i in range(t.size):
            pred.update(float(t[i]), p[i])
    fit_flight(t, p, FlightModel.from_settings(settings.ball, settings.air), fit_drag=True)


def _warm_plugin() -> Any:
    from distributed import WorkerPlugin

    class WarmKernels(WorkerPlugin):
        """Runs :func:`warm_kernels` once in every worker, including ones that join later."""

        name = "juggler-warm-kernels"

        def setup(self, worker: Any) -> None:
            warm_kernels()

    return WarmKernels()


class Sweep:
    """Where tasks run: in this process, or on a Dask cluster (a context manager)."""

    def __init__(
        self,
        workers: int | None = None,
        scheduler: str | None = None,
        progress: bool = True,
        connect_timeout_s: float = 20.0,
    ) -> None:
        self.workers, self.scheduler, self.progress = workers, scheduler, progress
        self.connect_timeout_s = connect_timeout_s
        self._client: Any = None
        self._cluster: Any = None

    @classmethod
    def from_args(cls, args: argparse.Namespace, progress: bool = True) -> Sweep:
        return cls(getattr(args, "workers", None), getattr(args, "scheduler", None), progress)

    @property
    def distributed(self) -> bool:
        return self.workers is not None or self.scheduler is not None

    @property
    def description(self) -> str:
        if self.scheduler is not None:
            return f"Dask cluster at {self.scheduler}"
        if self.workers is not None:
            return f"local Dask cluster, {self.workers} worker process(es)"
        return "in-process"

    def __enter__(self) -> Sweep:
        if not self.distributed:
            return self
        try:
            from distributed import Client, LocalCluster

            # Dask's INFO lines (scheduler and worker lifecycle) would drown the progress
            # bar; its import configures that logger, so this comes after it
            logging.getLogger("distributed").setLevel(logging.WARNING)

            if self.scheduler is not None:
                self._client = Client(self.scheduler, timeout=f"{self.connect_timeout_s}s")
            else:
                self._cluster = LocalCluster(
                    n_workers=self.workers,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    silence_logs=40,
                )
                self._client = Client(self._cluster)
        except (OSError, TimeoutError, ValueError) as exc:
            self.close()
            where = self.scheduler or "a local cluster"
            raise ClusterError(f"cannot use {where}: {exc}") from None
        self._client.register_plugin(_warm_plugin())
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    @property
    def worker_count(self) -> int:
        """Workers connected now (1 in-process)."""
        if self._client is None:
            return 1
        return len(self._client.scheduler_info(n_workers=-1)["workers"])

    def map(
        self,
        fn: Callable[[T], R],
        items: Sequence[T] | Iterable[T],
        desc: str,
        on_result: Callable[[R], dict[str, object] | None] | None = None,
    ) -> list[R]:
        """``[fn(item) for item in items]``, in order, with one progress bar over all
        workers. ``fn`` must be a module-level function (it is pickled by name);
        ``on_result(r)`` may return progress-bar postfix values, called as results come."""
        items = list(items)
        bar = tqdm(total=len(items), desc=desc, disable=not self.progress, leave=False)
        out: list[R] = []
        try:
            if self._client is None:
                for item in items:
                    out.append(fn(item))
                    self._step(bar, on_result, out[-1])
                return out
            from distributed import as_completed

            futures = [self._client.submit(fn, item, pure=False) for item in items]
            try:
                for fut in as_completed(futures):
                    self._step(bar, on_result, fut.result())
                return [f.result() for f in futures]
            finally:
                self._client.cancel(futures)
        finally:
            bar.close()

    @staticmethod
    def _step(bar: tqdm, on_result: Callable[[Any], Any] | None, result: Any) -> None:
        if on_result is not None:
            post = on_result(result)
            if post:
                bar.set_postfix(post, refresh=False)
        bar.update()


def cluster_error(command: str, exc: ClusterError) -> int:
    print(f"juggler {command}: {exc}", file=sys.stderr)
    return 2

"""`liv relabel --engine ray`: the parts of a relabelling scored by Ray Data actors, one model each.

What Ray owns: placing the actors on the cluster's CPUs or GPUs, handing each a part (a run of whole
episodes) as it frees up, moving the part's rows back to the driver, and restarting a dead actor and
redoing its part. What stays the project's: the settings record, the parts folder and its lock, the
reward convention, the merge. The driver writes every part file itself, as a part's rows arrive whole, so
the parts, their resume and the outputs are those of a run without Ray, and an actor killed mid-part
leaves nothing behind: its part is scored again, once. Every actor reads the dataset from its path (a
cluster needs it on a shared file system, and open-liv installed on every node).
"""

from __future__ import annotations

import logging
import os
import warnings
from typing import Iterator

import numpy as np

from .jobs import SettingError, literal

log = logging.getLogger(__name__)


class PartActor:
    """A Ray Data actor: `make(**kwargs)` built once (its model, its reader), then called on each part's row
    ({"part": k, ...}); the part's rows come back with their part number."""

    def __init__(self, make, kwargs: dict):
        self.work = make(**kwargs)

    def __call__(self, batch):
        import pyarrow as pa

        tables = []
        for row in batch.to_pylist():
            table = self.work(row)
            tables.append(table.append_column("part", pa.array(np.full(table.num_rows, row["part"]), pa.int64())))
        return pa.concat_tables(tables)


class RayEngine:
    """The driver's side: starts or joins Ray, runs a probe of an actor's size, and streams each scored
    part back whole. Checks its settings at construction, before anything is read."""

    def __init__(self, options):
        if options.actors is not None and options.actors < 1:
            raise SettingError("{} must be >= 1; got " + literal(options.actors), "actors")
        if not options.actor_cpus > 0:
            raise SettingError("{} must be > 0 (each actor's torch threads); got " + literal(options.actor_cpus),
                               "actor_cpus")
        if not options.actor_gpus >= 0:
            raise SettingError("{} must be >= 0; got " + literal(options.actor_gpus), "actor_gpus")
        try:
            import ray
            import ray.data  # noqa: F401
        except ImportError:
            raise SettingError("{} ray needs Ray Data, which is not installed: pip install 'open-liv[ray]' (or "
                               "'ray[data]')", "engine") from None
        self.options, self.started = options, False
        if options.ray_address is None and not ray.is_initialized():  # the Ray this engine starts: this machine's
            import torch

            self.check_fits(os.cpu_count() or 1, torch.cuda.device_count() if torch.cuda.is_available() else 0,
                            "this machine", certain=True)

    def check_fits(self, cpus: float, gpus: float, where: str, *, certain: bool) -> None:
        """An actor's share that no node offers (`cpus`, `gpus`: the most one node has; `where` names that
        node), for which Ray waits with no word. Refused where no node can ever offer it (`certain`: the Ray
        this engine starts here, which no node joins); on a cluster, which may add one (an autoscaler starts
        workers on demand), said at once as a warning naming the flag, and waited for."""
        for share, has, flag, kind in ((self.options.actor_cpus, cpus, "actor_cpus", "CPU"),
                                       (self.options.actor_gpus, gpus, "actor_gpus", "GPU")):
            if share <= has:
                continue
            needs = f"each actor needs {share:g} {kind}{'s' * (share > 1)}, but {where} has {has:g}"
            if not certain:
                log.warning("--%s / %s %g: %s; waiting for the cluster to add a node that has it; Ctrl-C to stop",
                            flag.replace("_", "-"), flag, share, needs)
                continue
            remedy = ("give {} 0 to score on CPUs, or join a cluster with GPUs ({})" if kind == "GPU" and not has
                      else "give {} " + literal(f"{has:g}") + " or less, or join a cluster with larger nodes ({})")
            raise SettingError("{} " + literal(f"{share:g}") + ": " + literal(needs) + " (Ray would wait for them "
                               "forever); " + remedy, flag, flag, "ray_address")

    def _start(self) -> None:
        import ray

        if not ray.is_initialized():
            local = self.options.ray_address is None
            # Ray core's own log says at error level that actor arguments live in the object store (its issue
            # 53727): not an error here; failures reach the driver as exceptions. RAY_BACKEND_LOG_LEVEL shows it.
            os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "fatal")
            try:
                with warnings.catch_warnings():  # (the client's "connection timed out" warning: said below, once)
                    warnings.filterwarnings("ignore", category=UserWarning, module=r"ray\.")
                    ray.init(address=self.options.ray_address, num_cpus=os.cpu_count() if local else None,
                             include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING,
                             configure_logging=True)
            except Exception as e:  # ConnectionError, Ray's AuthenticationError, a malformed address, ...
                ray.shutdown()  # (a failed client connection leaves its half-made state behind)
                cause = " ".join(f"{type(e).__name__}: {e}".split())
                if local:
                    raise RuntimeError(f"could not start Ray on this machine ({cause})") from None
                raise SettingError("{} " + literal(self.options.ray_address) + ": could not join the Ray cluster "
                                   "there (" + literal(cause) + "); check the address (ray://HOST:10001, or auto "
                                   "on a node of the cluster) and that the cluster is up", "ray_address") from None
            self.started = True
        try:
            nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
        except Exception:  # (a client that cannot list the nodes: Ray Data's own wait is all there is)
            nodes = []
        if nodes:  # the Ray started here holds this machine only; any other may grow
            self.check_fits(max(n.get("CPU", 0) for n in nodes), max(n.get("GPU", 0) for n in nodes),
                            "this machine's Ray" if self.started and self.options.ray_address is None
                            else "the largest live node of the Ray cluster",
                            certain=self.started and self.options.ray_address is None)
        import ray.data

        context = ray.data.DataContext.get_current()
        context.enable_progress_bars = False  # the relabelling's own bar counts frames
        context.print_on_execution_start = False
        logging.getLogger("ray.data").setLevel(logging.ERROR)  # ("progress bars disabled": by us)

    def probe(self, fn, *args):
        """`fn(*args)` run once as a task of an actor's size (its CPUs, its GPUs): what an actor will see."""
        import ray

        self._start()
        return ray.get(ray.remote(num_cpus=self.options.actor_cpus, num_gpus=self.options.actor_gpus)(fn).remote(*args))

    def actors(self) -> int:
        import ray

        if self.options.actors is not None:
            return self.options.actors
        offered = ray.cluster_resources()
        if self.options.actor_gpus > 0:
            return max(1, int(offered.get("GPU", 0) // self.options.actor_gpus))
        return max(1, int(offered.get("CPU", 1) // self.options.actor_cpus))

    def map_parts(self, make, kwargs: dict, items: list[dict], rows: dict[int, int], schema) -> Iterator:
        """(k, table of `schema`) for each item {"part": k, ...}, scored by actors that each build
        `make(**kwargs)` once, yielded as each part's `rows[k]` rows have arrived (in any order)."""
        import pyarrow as pa
        import ray.data

        if not items:
            return
        self._start()
        scored = ray.data.from_items(items, override_num_blocks=len(items)).map_batches(
            PartActor, batch_size=1, batch_format="pyarrow", fn_constructor_kwargs={"make": make, "kwargs": kwargs},
            compute=ray.data.ActorPoolStrategy(size=min(self.actors(), len(items))),
            num_cpus=self.options.actor_cpus, num_gpus=self.options.actor_gpus or None)
        # (Ray Data's defaults: a dead actor is restarted and its part scored again, without limit)
        waiting: dict[int, list] = {}
        for batch in scored.iter_batches(batch_size=None, batch_format="pyarrow"):
            ids = batch.column("part").to_numpy()
            for k in np.unique(ids).tolist():
                waiting.setdefault(k, []).append(batch.filter(pa.array(ids == k)).drop_columns(["part"]))
                if sum(t.num_rows for t in waiting[k]) == rows[k]:
                    whole = pa.concat_tables(waiting.pop(k))
                    yield k, pa.Table.from_arrays([whole.column(n).combine_chunks().cast(schema.field(n).type)
                                                   for n in schema.names], schema=schema)

    def close(self) -> None:
        """Stop Ray when this engine started it."""
        if self.started:
            import ray

            ray.shutdown()
            self.started = False

"""`pnoise sweep --on ray`: each cell a Ray task, on a cluster (``--address`` or ``RAY_ADDRESS``)
or on a Ray instance started for the sweep, writing into the sweep's ``--db``.

A task runs the local pool's cell function (``worker.run_one_cell``) unchanged: it claims
the cell, resumes the cell's interrupted or failed run or trains a new one, and heartbeats the
claim. What Ray adds is placement (each task declares the CPUs its run uses, and a GPU with
``--device cuda``) and retries: a task whose worker process or node dies runs again, up to
``MAX_RETRIES`` times. The retry claims under the same owner token as its dead attempt
(``storage.claims.claims_owned_by``), so it takes over the claim that attempt left active,
whose heartbeat may look alive for a while yet, and resumes that attempt's run from its last
resume checkpoint; every other sweep still skips the cell.

With ``--population K`` a task is one population (``population.run_population_cells``, as a
local worker runs it): it claims its cells under one owner token, trains them as one population,
those with a resumable run as members resumed on it, and heartbeats every claim. It declares the
memory its members need (``population.population_memory``), so Ray places it on a node
that has it, and the sweep refuses a population that no node of the cluster could hold.

Ray is an optional extra and is imported only here, inside the functions that use it, when a
sweep runs on it: `import ray` takes 3-4 s on the project's dev machine (``python -X importtime
-c "import ray"``), which a local sweep, a worker process or ``pnoise --help`` would otherwise
pay. Everything that can refuse the sweep (no Ray, no cluster at the address, an SQLite file with a multi-node
cluster) is checked before the database is opened: one line, exit 2, nothing stored.
"""

from __future__ import annotations

import logging
import os
import socket
import uuid
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

from rich.console import Console
from sqlalchemy import make_url, select

from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.errors import UsageError
from pnoise_cli.population.checks import population_memory
from pnoise_cli.sweep.population import cell_futures, run_population_cells
from pnoise_cli.sweep.progress import cell_label, report_cells, sweep_progress
from pnoise_cli.sweep.worker import CellOutcome, init_sweep_worker, run_one_cell
from storage.claims import claims_owned_by
from storage.db import DATA_DIR_ENV, DEFAULT_DATA_DIR_NAME, open_database, resolve_url
from storage.models import Claim

#: Runs of a task after the first when its worker process or node dies (not when the cell
#: raised: a cell that failed fails the same way again, as in a local sweep).
MAX_RETRIES = 3
#: How long the address may take to accept a TCP connection: ray.init itself waits minutes
#: for a cluster that is not there.
CONNECT_TIMEOUT_S = 5.0
#: How often the sweep looks for finished cells and for retried ones (in the database).
POLL_SECONDS = 1.0
#: How long an interrupted sweep waits for its running cells to mark their runs interrupted.
CANCEL_WAIT_S = 60.0
#: Environment a worker needs from the sweep's: Ray starts workers with the raylet's own.
FORWARDED_ENV_PREFIXES = ("PNOISE_", "MUJOCO_GL")
RAY_MISSING = 'Ray is not installed: --on ray needs the ray extra (pip install -e ".[ray]")'


@dataclass(frozen=True)
class RayCluster:
    """The cluster the sweep is connected to."""

    where: str  # its address, or "a local Ray instance"
    nodes: int
    cpus: float
    gpus: float
    #: The most memory one alive node offers tasks (Ray's "memory" resource, bytes), or None
    #: where Ray reports none: what a population, one task, must fit in.
    node_memory: float | None
    db_url: str  # the sweep's database, resolved as every worker must open it
    data_dir: str | None  # PNOISE_DATA_DIR for a server database, absolute; None for SQLite
    pin_node: str | None  # the node every task must run on (SQLite: the one beside the file)

    def describe(self) -> str:
        gpus = f", {self.gpus:g} GPUs" if self.gpus else ""
        nodes = "1 node" if self.nodes == 1 else f"{self.nodes} nodes"
        return f"on Ray ({self.where}): {nodes}, {self.cpus:g} CPUs{gpus}"


def check_database_for_cluster(db_url: str, node_count: int, data_dir: str | None = None) -> None:
    """Refuse a database the cluster's nodes cannot all write: with more than one node, an SQLite
    file would be written from several machines (over a network file system, where SQLite's
    locking does not hold, or as a different file on each), and checkpoints and recordings must
    go to a folder every node mounts, named by PNOISE_DATA_DIR. One node may use SQLite."""
    if node_count <= 1:
        return
    url = make_url(db_url)
    if url.get_backend_name() == "sqlite":
        raise UsageError(
            f"the database {url.database} is an SQLite file, and the Ray cluster has {node_count} nodes:"
            " workers on other nodes cannot share it safely; use a PostgreSQL server"
            " (--db postgresql+psycopg://user@host/name) that every node reaches"
        )
    if not data_dir:
        raise UsageError(
            f"{DATA_DIR_ENV} is not set, and the Ray cluster has {node_count} nodes: checkpoints and"
            f" recordings must go to a folder every node mounts; set {DATA_DIR_ENV} to it"
        )


def connect(address: str | None, db: str | None) -> RayCluster:
    """Import Ray, reach the cluster (a local instance without an address) and check the database
    against it; a one-line UsageError when any of that fails. Opens no database."""
    try:
        import ray
    except ImportError as exc:
        raise UsageError(f"{RAY_MISSING} ({exc})") from None
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address is not None:
        probe(address)
    db_url = resolve_url(db)
    sqlite = db_url.startswith("sqlite")
    data_dir = None
    if not sqlite:
        # As storage.db resolves it in the sweep's own folder: the workers' folder is another.
        value = os.environ.get(DATA_DIR_ENV)
        data_dir = os.path.abspath(os.path.expanduser(value or DEFAULT_DATA_DIR_NAME))
    try:
        ray.init(
            address=address,
            logging_level=logging.WARNING,
            log_to_driver=False,  # a cell's error comes back with its task; its log stays quiet
            runtime_env={"env_vars": worker_env(data_dir)},
        )
    except Exception as exc:
        raise UsageError(f"cannot connect to the Ray cluster at {address}: {first_line(exc)}") from None
    try:
        nodes = [node for node in ray.nodes() if node.get("Alive")]
        check_database_for_cluster(db_url, len(nodes), os.environ.get(DATA_DIR_ENV) if not sqlite else None)
        resources = ray.cluster_resources()
        node_memory = max((float(n.get("Resources", {}).get("memory", 0)) for n in nodes), default=0.0)
        # SQLite: every cell on this node, beside the file, even if an autoscaler adds nodes later.
        pin = ray.get_runtime_context().get_node_id() if sqlite else None
    except BaseException:
        ray.shutdown()
        raise
    return RayCluster(
        where=address or "a local Ray instance",
        nodes=len(nodes),
        cpus=float(resources.get("CPU", 0)),
        gpus=float(resources.get("GPU", 0)),
        node_memory=node_memory or None,
        db_url=db_url,
        data_dir=data_dir,
        pin_node=pin,
    )


def probe(address: str) -> None:
    """A TCP connection to the address's host and port, or a one-line UsageError: "auto" and
    "local" name no server, and ray.init finds or starts one itself."""
    if address in ("auto", "local"):
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise UsageError(f"--address {address!r}: expected host:port (e.g. 10.0.0.5:6379), auto or local")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        reason = exc.strerror or str(exc) or type(exc).__name__
        raise UsageError(
            f"cannot reach the Ray cluster at {address}: {reason} (is `ray start --head` running there?)"
        ) from None


def worker_env(data_dir: str | None) -> dict[str, str]:
    """The sweep's pnoise settings for its workers, the data folder resolved here."""
    env = {k: v for k, v in os.environ.items() if k.startswith(FORWARDED_ENV_PREFIXES)}
    if data_dir is not None:
        env[DATA_DIR_ENV] = data_dir
    return env


def first_line(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[0] if lines else type(exc).__name__


def cell_resources(config: RunConfig) -> dict[str, Any]:
    """What a cell's task declares: its torch threads as CPUs, and a GPU when its agent was told
    to use CUDA (``auto`` takes no GPU from the scheduler, so it may land on a node without)."""
    return {
        "num_cpus": max(1, config.protocol.threads),
        "num_gpus": gpus_for(getattr(config.agent, "device", None)),
    }


def gpus_for(device: str | None) -> int:
    """The GPUs a task asks Ray for: one where it was told cuda (or cuda:N), else none."""
    return 1 if device is not None and device.startswith("cuda") else 0


def check_gpus(cluster: RayCluster, configs: list[RunConfig], population_device: str | None) -> str | None:
    """The populations' device on ``cluster`` (``auto``: cuda where the cluster has a GPU, else
    the CPU); a one-line UsageError where cells (Atari agents told ``--device cuda``) or
    populations need a GPU and none of the cluster's nodes has one: Ray would wait for it
    forever."""
    if population_device == "auto":
        return "cuda" if cluster.gpus else None
    wanted = gpus_for(population_device) or any(cell_resources(c)["num_gpus"] for c in configs)
    if wanted and not cluster.gpus:
        raise UsageError(
            f"--device cuda: the Ray cluster has no GPU ({cluster.describe()}): leave --device out,"
            " or add a node with one"
        )
    return population_device


def population_resources(cells: list[RunConfig], device: str | None = None) -> dict[str, Any]:
    """What a population's task declares: its members' torch threads as CPUs (they share
    ``protocol.threads``), the memory its K members need, so that Ray packs no node past it, and
    a GPU where it trains on one (``device``, ``--device cuda``)."""
    threads = max(c.protocol.threads for c in cells)
    needs = sum(e.total for e in population_memory(cells))
    return {"num_cpus": max(1, threads), "num_gpus": gpus_for(device), "memory": needs}


# --- in the Ray worker -----------------------------------------------------------------------------

_worker_ready = False


def ready_worker() -> None:
    """Once per worker process (Ray reuses them): the thread that heartbeats the claims and ends
    the task if the raylet, this process's parent, is gone. No stop flag: a stopped sweep cancels
    its tasks instead."""
    global _worker_ready
    if not _worker_ready:
        init_sweep_worker(None)
        _worker_ready = True


def train_cell_task(
    config: RunConfig, db_url: str, tag: str | None, restart: bool, owner: str
) -> CellOutcome | None:
    """The Ray task of one cell: the local pool's cell function, claiming under ``owner`` (one
    token per sweep cell, the same for each retry of its task)."""
    ready_worker()
    with claims_owned_by(owner):
        return run_one_cell(config, db_url, tag, restart)


def train_population_task(
    population: tuple[list[RunConfig], str | None], db_url: str, tag: str | None, restart: bool, owner: str
) -> list[CellOutcome] | None:
    """The Ray task of one population: the local pool's population function, claiming every cell
    under ``owner`` (one token per population, the same for each retry: a retry takes over the
    claims its dead attempt left and resumes the members' runs together from their last resume
    checkpoints, as a local sweep resumes a stopped population). ``population``: its cells and the
    device it trains on (None: the CPU)."""
    configs, device = population
    ready_worker()
    with claims_owned_by(owner):
        return run_population_cells(configs, db_url, tag, restart, device)


# --- in the sweep ----------------------------------------------------------------------------------


class CellLost(RuntimeError):
    """A cell whose task Ray gave up on: its worker or node died on every try."""


def run_cells(
    cluster: RayCluster,
    todo: list[RunConfig],
    tag: str | None,
    restart: bool,
    console: Console,
    populations: list[list[RunConfig]] | None = None,
    population_device: str | None = None,
) -> int:
    """Submit every cell (or, with ``populations``, every population: ``population.populations``
    of ``todo``, trained on ``population_device``), then print on ``console`` one line per cell as
    it ends (as a local sweep does) and per retried task, under the sweep's live count; returns
    how many cells failed."""
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    progress = sweep_progress(console)
    console.print(cluster.describe(), markup=False, highlight=False, soft_wrap=True)
    sweep_id = uuid.uuid4().hex[:16]
    placement: dict[str, Any] = {"max_retries": MAX_RETRIES}
    if cluster.pin_node is not None:
        placement["scheduling_strategy"] = NodeAffinitySchedulingStrategy(cluster.pin_node, soft=False)
    # One task per cell, or per population: (its argument, its cells, what it asks for, its label).
    task: Any  # a Ray remote function of train_cell_task or of train_population_task
    units: list[tuple[Any, list[RunConfig], dict[str, Any], str]]
    if populations is None:
        kind, task = "cell", ray.remote(train_cell_task)
        units = [(config, [config], cell_resources(config), cell_label(config)) for config in todo]
    else:
        kind, task = "population", ray.remote(train_population_task)
        units = [
            (
                (cells, population_device),
                cells,
                population_resources(cells, population_device),
                f"population {i + 1} of {len(populations)} ({len(cells)} cells)",
            )
            for i, cells in enumerate(populations)
        ]
    refs: dict[Any, list[RunConfig]] = {}
    labels: dict[str, str] = {}
    for index, (argument, cells, resources, text) in enumerate(units):
        owner = f"ray sweep {sweep_id} {kind} {index}"
        ref = task.options(**resources, **placement).remote(argument, cluster.db_url, tag, restart, owner)
        refs[ref] = cells
        labels[owner] = text
    retries = RetryWatch(cluster.db_url, sweep_id, labels)
    failures = 0
    pending = list(refs)
    with progress:
        bar = progress.add_task("sweep", total=len(todo), last="")
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1, timeout=POLL_SECONDS)
                for line in retries.poll():
                    progress.console.print(line, markup=False, highlight=False, soft_wrap=True)
                for ref in done:
                    cells = refs[ref]
                    outcome = settle(ref)
                    futures = [outcome] if populations is None else cell_futures(outcome, len(cells))
                    failures += report_cells(progress, bar, cells, futures)
        except KeyboardInterrupt:
            stop_tasks(pending)
            raise
        finally:
            retries.close()
            ray.shutdown()
    return failures


def settle(ref: Any) -> Future[Any]:
    """The task's outcome as the Future a local sweep's line is printed from, its error as the
    cell raised it (not Ray's wrapper with the worker's traceback)."""
    import ray
    from ray.exceptions import RayTaskError

    future: Future[Any] = Future()
    try:
        future.set_result(ray.get(ref))
    except RayTaskError as exc:
        cause = exc.cause if isinstance(exc.cause, Exception) else RuntimeError(first_line(exc))
        future.set_exception(cause)
    except ray.exceptions.RayError as exc:
        why = f"{type(exc).__name__}: {first_line(exc)}"
        future.set_exception(CellLost(f"Ray gave up on the cell after {MAX_RETRIES + 1} tries: {why}"))
    return future


def stop_tasks(pending: list[Any]) -> None:
    """The sweep was interrupted: cancel the cells not done (a running one gets KeyboardInterrupt,
    marks its run interrupted and releases its claim, as after Ctrl-C locally), and wait a while
    for those writes before the sweep exits and Ray ends its workers."""
    import ray

    for ref in pending:
        ray.cancel(ref)
    if pending:
        ray.wait(pending, num_returns=len(pending), timeout=CANCEL_WAIT_S)


class RetryWatch:
    """Notices the sweep's tasks that Ray retried: the claim of a task's owner token (a cell's, or
    a population's) changed hands (the retry took over what its dead attempt left, or claimed
    again after it)."""

    def __init__(self, db_url: str, sweep_id: str, labels: dict[str, str]) -> None:
        self.db = open_database(db_url, read_only=True)
        self.prefix = f"ray sweep {sweep_id} "
        self.labels = labels
        #: Per owner: the worker that holds its claims now, and every worker that ever held one.
        #: A population's retry takes its claims over one by one, so for a moment some rows name
        #: the new worker and some the dead one: only a worker not seen before is a retry.
        self.holders: dict[str, tuple[str, int]] = {}
        self.seen: dict[str, set[tuple[str, int]]] = {}

    def poll(self) -> list[str]:
        query = (
            select(Claim.owner, Claim.host, Claim.pid)
            .where(Claim.owner.startswith(self.prefix, autoescape=True))
            .order_by(Claim.id)
        )
        try:
            with self.db.session() as session:
                rows = session.execute(query).all()
        except Exception:  # a busy database: the next poll looks again
            return []
        lines = []
        for owner, host, pid in rows:  # (the newest claim of an owner comes last)
            if owner is None:
                continue
            before, seen = self.holders.get(owner), self.seen.setdefault(owner, set())
            if (host, pid) in seen:
                continue
            if before is not None:
                noun = owner.removeprefix(self.prefix).split(" ")[0]  # "cell" or "population"
                lines.append(
                    f"retried: {self.labels.get(owner, owner)}: its worker ({before[0]} pid {before[1]})"
                    f" died; Ray runs the {noun} again ({host} pid {pid})"
                )
            seen.add((host, pid))
            self.holders[owner] = (host, pid)
        return lines

    def close(self) -> None:
        self.db.close()

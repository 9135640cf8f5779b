"""Evaluation tasks on Ray: a local instance, or a running cluster.

``--backend ray`` starts a local Ray instance for the run
(``ray.init(num_cpus=workers or None, include_dashboard=False, log_to_driver=False)``) and
shuts it down at the end; ``--backend ray --address auto`` (or ``HOST:PORT`` of the head
node) joins a running cluster and leaves it running.  A process that has already called
``ray.init`` (a notebook, the tests) is used as it is.  Each task is a ``ray.remote``
function of one CPU; ``ray.wait`` hands each result back as it completes, and it is stored at
once.  On Ctrl-C the pending tasks are cancelled.

Every node needs the project installed with the cluster extra
(``pip install 'trr-edge[export,emg2pose,cluster]'``) and the data directory at the same
path (:mod:`export.backends.tasks`).  Without Ray: a :class:`UserError` saying how to install
it.  ``HOST:PORT`` is tried with a plain TCP connection first (5 s), because Ray itself waits
minutes for an address that does not answer.
"""

import logging
import signal
import socket

from edge.errors import UserError
from export.backends.tasks import TaskFailure, call_task

log = logging.getLogger(__name__)

CONNECT_TIMEOUT_S = 5.0


def import_ray():
    """The ray module, or a :class:`UserError` saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise UserError("the ray backend needs Ray: pip install 'trr-edge[cluster]' (or run "
                        "with --backend local)") from exc
    return ray


def check_address(address):
    """Raise :class:`UserError` unless ``address`` (``auto``, ``HOST:PORT`` or
    ``ray://HOST:PORT``) can be a Ray cluster's, and a ``HOST:PORT`` answers."""
    if address == "auto":
        return
    hostport = address.split("://", 1)[1] if "://" in address else address
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise UserError(f"--address {address!r} is not a Ray address; give auto (a cluster "
                        "started on this node with 'ray start') or HOST:PORT of the head node")
    try:
        socket.create_connection((host.strip("[]"), int(port)), CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise UserError(f"--address {address}: no Ray cluster answers there "
                        f"({exc.strerror or exc}); start one with 'ray start --head' on the "
                        "head node and give its address, or leave out --address for a local "
                        "instance") from None


class RayBackend:
    """Runs tasks as Ray tasks (module docstring)."""

    name = "ray"

    def __init__(self, workers=None, address=None):
        self.ray = import_ray()
        if address:
            check_address(address)  # before any work: a wrong address is a user error
        self.workers, self.address = workers, address
        self.started = False
        self.cpus = 0

    def __enter__(self):
        ray = self.ray
        # ray.init installs its own SIGTERM/SIGINT handlers in this process; ours (and the
        # default ones) come back when the run ends (__exit__)
        self._handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
        if ray.is_initialized():
            log.info("using the Ray instance this process is already connected to")
        elif self.address:
            try:
                ray.init(address=self.address, log_to_driver=False)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise UserError(f"--address {self.address}: cannot join the Ray cluster "
                                f"({' '.join(str(exc).split())}); start one with 'ray start "
                                "--head', or leave out --address for a local instance"
                                ) from None
        else:
            ray.init(num_cpus=self.workers or None, include_dashboard=False,
                     log_to_driver=False)
            self.started = True
        self.cpus = int(ray.cluster_resources().get("CPU", 0))
        return self

    def __exit__(self, *exc):
        if self.started:
            self.ray.shutdown()
            self.started = False
        for sig, handler in getattr(self, "_handlers", {}).items():
            if handler is not None and signal.getsignal(sig) is not handler:
                signal.signal(sig, handler)
        return False

    def where(self, n_tasks):
        if self.started:
            what = "local instance"
        elif self.address:
            what = f"cluster {self.address}"
        else:
            what = "the Ray instance of this process"
        return f"ray ({what}, {self.cpus} CPUs)"

    def run(self, work, tasks):
        """Yield ``(task, TaskResult or TaskFailure)`` of ``work(task)`` as each task completes."""
        ray = self.ray
        remote = ray.remote(num_cpus=1)(call_task)
        refs = {remote.remote(work, t): t for t in tasks}
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    yield refs[ref], self._get(ref)
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)

    def _get(self, ref):
        try:
            return self.ray.get(ref)
        except Exception as exc:  # a worker or node lost: Ray's errors have many classes
            first = (str(exc).strip().splitlines() or [""])[0]
            return TaskFailure(f"{type(exc).__name__}: {first}")

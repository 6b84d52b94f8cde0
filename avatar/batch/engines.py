"""Where batch items run: worker processes on this machine, or Ray actors on a cluster.

An engine has ``slots`` (one per worker), ``submit(slot, index, item)``, ``wait(busy,
timeout)`` -> events ``(slot, "result", (index, payload))`` or ``(slot, "crash", text)``,
``worker_name(slot)``, ``kill(slot)`` and ``close()``.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import signal
import time

from avatar.batch.inputs import BatchItem
from avatar.batch.worker import build_item, worker_main
from avatar.config import BuildConfig, config_from_dict
from avatar.system import limit_threads


class LocalEngine:
    """Worker processes on this machine (spawned: no inherited OpenGL or torch state)."""

    name = "local"

    def __init__(self, workers: int, config: BuildConfig):
        self.ctx = multiprocessing.get_context("spawn")
        self.config_dict = config.to_dict()
        self.threads = max(1, (os.cpu_count() or 1) // workers)
        self.slots: list = [None] * workers
        for slot in range(workers):
            self._start(slot)

    def _start(self, slot: int) -> None:
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(target=worker_main, args=(child, self.config_dict, self.threads),
                                daemon=True, name=f"avatar-worker-{slot}")
        proc.start()
        child.close()
        self.slots[slot] = (proc, parent)

    def submit(self, slot: int, index: int, item: BatchItem) -> None:
        task = (index, str(item.source), item.key)
        proc, conn = self.slots[slot]
        if proc.is_alive():
            try:
                conn.send(task)
                return
            except (BrokenPipeError, OSError):
                pass
        proc.join(timeout=5)  # died while idle: replace it and hand the item to the new one
        self._start(slot)
        self.slots[slot][1].send(task)

    def worker_name(self, slot: int) -> str:
        return f"local-{self.slots[slot][0].pid}"

    def wait(self, busy: set[int], timeout: float):
        """Events: (slot, "result", (index, payload)) or (slot, "crash", description)."""
        handles = {}
        for slot in busy:
            proc, conn = self.slots[slot]
            handles[conn] = (slot, "conn")
            handles[proc.sentinel] = (slot, "dead")
        events, seen = [], set()
        for ready in multiprocessing.connection.wait(list(handles), timeout):
            slot, kind = handles[ready]
            if slot in seen:
                continue
            proc, conn = self.slots[slot]
            if kind == "conn" or conn.poll():
                try:
                    events.append((slot, "result", conn.recv()))
                    seen.add(slot)
                    continue
                except (EOFError, OSError):
                    pass
            proc.join(timeout=5)
            code = proc.exitcode
            what = (f"signal {-code} ({signal.Signals(-code).name})" if code is not None and code < 0
                    else f"exit code {code}")
            hint = " (out of memory?)" if code == -signal.SIGKILL else ""
            events.append((slot, "crash", f"the worker process died: {what}{hint}"))
            seen.add(slot)
            self._start(slot)
        return events

    def kill(self, slot: int) -> None:
        proc, _ = self.slots[slot]
        proc.kill()
        proc.join(timeout=5)
        self._start(slot)

    def close(self) -> None:
        for proc, conn in self.slots:
            try:
                conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        for proc, _ in self.slots:
            proc.join(timeout=3)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=3)


class RayEngine:
    """Ray actors (one per worker, models loaded once each); photos travel as bytes."""

    name = "ray"

    def __init__(self, workers: int, config: BuildConfig, address: str | None):
        host = (address or "127.0.0.1").rsplit(":", 1)[0]
        local = host in ("127.0.0.1", "localhost", "::1")
        if local:
            # Ray replaces a loopback address by the machine's network address unless it runs
            # in single-node mode; a local batch keeps every socket on the loopback interface.
            # (Read when ray is first imported.)
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        try:
            import ray
        except ImportError as exc:
            from avatar.errors import DependencyError

            raise DependencyError("--engine ray needs Ray: pip install 'avatar[distributed]' "
                                  f"(ray==2.60.0) ({exc})") from exc
        self.ray = ray
        self._owns = not ray.is_initialized()
        if self._owns:
            ray.init(address=address, include_dashboard=False, log_to_driver=False,
                     configure_logging=False, **({"_node_ip_address": "127.0.0.1"} if local else {}))
        threads = max(1, int(ray.available_resources().get("CPU", 1)) // workers)

        @ray.remote(num_cpus=1, max_restarts=0)
        class Worker:
            def __init__(self, config_dict):
                limit_threads(threads)
                self.config = config_from_dict(config_dict)

            def build(self, data: bytes, key: str, label: str):
                return build_item(data, key, self.config, label)

            def name(self):
                return f"ray-{os.getpid()}@{os.uname().nodename}"

        self._cls = Worker
        self.config_dict = config.to_dict()
        self.slots = [self._cls.remote(self.config_dict) for _ in range(workers)]
        self.pending: dict = {}  # object ref -> (slot, index)
        self.names: dict[int, str] = {}

    def submit(self, slot: int, index: int, item: BatchItem) -> None:
        try:
            data = item.source.read_bytes()
        except OSError:
            data = b""  # fails in the worker as an empty file, like a local item
        ref = self.slots[slot].build.remote(data, item.key, str(item.source))
        self.pending[ref] = (slot, index)

    def worker_name(self, slot: int) -> str:
        if slot not in self.names:
            try:
                self.names[slot] = self.ray.get(self.slots[slot].name.remote(), timeout=30)
            except Exception:  # noqa: BLE001 - a name is cosmetic
                self.names[slot] = f"ray-{slot}"
        return self.names[slot]

    def wait(self, busy: set[int], timeout: float):
        refs = [r for r, (slot, _) in self.pending.items() if slot in busy]
        if not refs:
            time.sleep(timeout)
            return []
        ready, _ = self.ray.wait(refs, num_returns=1, timeout=timeout)
        events = []
        for ref in ready:
            slot, index = self.pending.pop(ref)
            try:
                events.append((slot, "result", (index, self.ray.get(ref))))
            except self.ray.exceptions.RayError as exc:
                events.append((slot, "crash", f"the Ray worker died: {type(exc).__name__}: "
                                              f"{str(exc).splitlines()[0][:200]}"))
                self._restart(slot)
        return events

    def _restart(self, slot: int) -> None:
        self.ray.kill(self.slots[slot], no_restart=True)
        self.slots[slot] = self._cls.remote(self.config_dict)
        self.names.pop(slot, None)

    def kill(self, slot: int) -> None:
        for ref, (s, _) in list(self.pending.items()):
            if s == slot:
                del self.pending[ref]
        self._restart(slot)

    def close(self) -> None:
        for actor in self.slots:
            self.ray.kill(actor, no_restart=True)
        if self._owns:
            self.ray.shutdown()

"""`station serve` (the service, dashboard and its workers) and `station worker`."""
from __future__ import annotations

import logging
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Optional

import typer

from station.cli.apps import app
from station.cli.common import EXIT_BAD_INPUT, fail

log = logging.getLogger("station.serve")


def _settings(config: Optional[Path]):
    from station.config import load_settings
    from station.errors import SettingsError

    try:
        s = load_settings(config)
        s.check()
        return s
    except SettingsError as exc:
        fail(str(exc), EXIT_BAD_INPUT)


def _die_with_parent() -> None:
    """In the child: get SIGTERM when the service process dies, however it dies (Linux). The
    worker also watches its parent (``--parent-pid``): gone, it hands its job back and exits."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _exit_on_signal(signum, frame) -> None:
    raise SystemExit(128 + signum)


class Supervisor:
    """Starts the worker processes and starts again any that exits while the service runs.
    Each worker exits by itself when this process is gone (``--parent-pid``)."""

    def __init__(self, config: Optional[Path], settings):
        import os

        base = ([sys.executable, "-m", "station", "worker", "--parent-pid", str(os.getpid())]
                + (["--config", str(config)] if config else []))
        # one process per processing worker: the stages are CPU-bound
        self.commands = [base + ["--role", "capture"]] + [base + ["--role", "process"]] * settings.workers
        self.procs: list[subprocess.Popen | None] = [None] * len(self.commands)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._watch, daemon=True)

    def start(self) -> None:
        for i in range(len(self.commands)):
            self._spawn(i)
        self.thread.start()

    def _spawn(self, i: int) -> None:
        self.procs[i] = subprocess.Popen(self.commands[i], preexec_fn=_die_with_parent)

    def _watch(self) -> None:
        while not self.stop.wait(2.0):
            for i, p in enumerate(self.procs):
                if p is not None and p.poll() is not None:
                    log.warning("worker %s exited with %s; starting it again", self.commands[i][-3:], p.returncode)
                    self._spawn(i)

    def close(self) -> None:
        self.stop.set()
        for p in self.procs:
            if p is not None and p.poll() is None:
                p.terminate()
        for p in self.procs:
            if p is not None:
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()


@app.command("serve")
def serve(
    config: Optional[Path] = typer.Option(None, "--config", help="TOML configuration file (default: SQLite in "
                                          "./station-data and the simulated rig)."),
    host: Optional[str] = typer.Option(None, "--host", help="Bind address (overrides the configuration)."),
    port: Optional[int] = typer.Option(None, "--port", help="Port (overrides the configuration)."),
) -> None:
    """Run the service and dashboard, with its capture worker and processing workers."""
    import uvicorn

    from station.app import create_app
    from station.config import load_settings
    from station.errors import SettingsError

    try:
        over = {k: v for k, v in (("host", host), ("port", port)) if v is not None}
        settings = load_settings(config, **over)
        application = create_app(settings)
    except SettingsError as exc:
        fail(str(exc), EXIT_BAD_INPUT)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    # a job is re-queued only once its worker is known gone (a process of this machine that no
    # longer runs) or its lease has expired; the workers of a service killed before hand theirs
    # back by themselves, and the new workers take over any other when its lease expires
    requeued = application.state.store.requeue_orphans(lease_s=settings.lease_s)
    if requeued:
        log.info("re-queued %d interrupted jobs; they resume from their last finished stage", requeued)
    sup = Supervisor(config, settings) if settings.spawn_workers else None
    if sup is not None:
        if host or port:
            import os

            if host:
                os.environ["STATION_HOST"] = host
            if port:
                os.environ["STATION_PORT"] = str(port)
        sup.start()
    typer.echo(f"station: dashboard on http://{settings.host}:{settings.port}/ "
               f"({'simulated rig' if settings.simulated else 'rig from ' + str(config)}, data in {settings.data_dir})")
    # uvicorn re-raises SIGTERM/SIGINT after its graceful shutdown: turn them into SystemExit so
    # that the workers are stopped below
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, _exit_on_signal)
    try:
        uvicorn.run(application, host=settings.host, port=settings.port, log_level="info")
    finally:
        if sup is not None:
            sup.close()


@app.command("worker")
def worker(
    config: Optional[Path] = typer.Option(None, "--config", help="TOML configuration file."),
    role: str = typer.Option("all", "--role", help="capture (owns the rig), process (pipeline stages) or all."),
    count: int = typer.Option(1, "--count", min=1, max=64, help="Worker threads of this role."),
    parent_pid: Optional[int] = typer.Option(None, "--parent-pid", hidden=True,
                                             help="Exit (handing the jobs back) when this process is gone."),
) -> None:
    """Run queue workers until stopped (SIGTERM or Ctrl-C)."""
    from station.worker import ROLES, run_workers

    if role not in ROLES:
        fail(f"--role {role!r}: expected one of {', '.join(ROLES)}", EXIT_BAD_INPUT)
    if role == "capture" and count != 1:
        fail("--role capture runs exactly one worker (one rig)", EXIT_BAD_INPUT)
    settings = _settings(config)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    run_workers(settings, role, count, stop, parent_pid=parent_pid)

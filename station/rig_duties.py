"""The rig's side of a worker of role ``capture`` or ``all`` (`RigDuties`, a part of
`station.worker.Worker`): the e-stop (the station's flag and the trigger box's hardware input,
`_estop_input_engaged`; the rig stopped at once, `_stop_rig`), the devices' health reports
(`report_health`) and the capture stage watched for the e-stop while it runs (`_capture`).
"""
from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.errors import CaptureAborted, DriverError
from pipeline.stage import write_json
from station.errors import EstopEngaged
from station.rig import backend

if TYPE_CHECKING:
    from station.stage_core import Stage

log = logging.getLogger("station.worker")

#: How often the capture worker looks at the e-stop while a capture runs, s, when the settings
#: do not say (`Settings.estop_watch_s`).
ESTOP_WATCH_S = 0.05
#: After the trigger box's hardware e-stop input could not be read, wait this long before the
#: next try, s (an unreachable box must not slow the worker's loop down).
ESTOP_INPUT_RETRY_S = 2.0
#: The reason the station's e-stop gets when the trigger box's hardware input engages it.
HARDWARE_ESTOP_REASON = "hardware e-stop input of the trigger box"


class RigDuties:
    """The rig's duties of a `station.worker.Worker`: it provides ``settings``, ``store``,
    ``role`` and the e-stop and health state (``_estop_handled``, ``_estop_count``,
    ``_estop_input_retry_at``, ``_next_health``)."""

    def _rig_housekeeping(self) -> None:
        """Between jobs: engage the e-stop from the trigger box's input, stop the rig once when the
        e-stop is engaged, and report the devices' health when it is due."""
        self._estop_input_engaged()        # the trigger box's hardware input engages the e-stop
        flag = self.store.flag("estop")
        engaged = flag is not None
        if engaged and not self._estop_handled:
            self._stop_rig(_estop_reason(flag))
            self._estop_handled = True
            self._next_health = 0.0
        elif not engaged:
            self._estop_handled = False
        if time.monotonic() >= self._next_health:
            self.report_health()

    def _stop_rig(self, reason: str) -> None:
        """The e-stop: abort the capture in progress and stop the rig's devices at once
        (`station.rig.RigBackend.abort`: trigger box and turntable ABORT, lights off)."""
        try:
            errors = self._with_rig(lambda rig: rig.abort(reason)) or []
        except Exception:  # noqa: BLE001 - an unreachable rig: nothing to stop, the e-stop stays engaged
            log.exception("e-stop: the rig could not be reached")
            return
        for err in errors:
            log.error("e-stop: could not stop %s", err)

    def _estop_input_engaged(self) -> bool:
        """Read the trigger box's hardware e-stop input; when it is asserted (or was, since the
        last read: its count changed) engage the station's e-stop, reason
        `HARDWARE_ESTOP_REASON`. While the input stays asserted a cleared e-stop is engaged
        again. Returns whether the input is or was asserted."""
        if time.monotonic() < self._estop_input_retry_at:
            return False
        try:
            st = backend(self.settings).estop_input()
        except Exception as exc:  # noqa: BLE001 - an unreachable box (or rig) must not stop the worker's loop
            self._estop_input_retry_at = time.monotonic() + ESTOP_INPUT_RETRY_S
            log.debug("e-stop input not read: %s", exc)
            return False
        last, self._estop_count = self._estop_count, int(st["count"])
        pressed = bool(st["asserted"]) or (last is not None and st["count"] != last)
        if pressed and self.store.flag("estop") is None:
            self.store.set_flag("estop", {"reason": HARDWARE_ESTOP_REASON, "at": time.time()})
            log.warning("e-stop engaged by the %s", HARDWARE_ESTOP_REASON)
        return pressed

    def _with_rig(self, fn) -> Any:
        """``fn`` of this process's rig; None where a device refused it (logged)."""
        try:
            return fn(backend(self.settings))
        except DriverError as exc:
            log.warning("rig: %s", exc)
            return None

    def report_health(self) -> None:
        """Report the rig's devices' health to the store (``devices``), and when to do it next."""
        try:
            reports = backend(self.settings).health()
        except Exception as exc:  # noqa: BLE001 - an unreachable rig is a health report too
            reports = [{"name": "rig", "kind": "rig", "ok": False, "error": str(exc)}]
        self.store.set_devices(reports)
        self._next_health = time.monotonic() + self.settings.health_s

    def _capture(self, job_dir: Path, st: Stage) -> None:
        """The capture stage, watched: every ``settings.estop_watch_s`` the station's e-stop flag and the
        trigger box's hardware e-stop input are looked at; when the e-stop is engaged the rig
        is stopped at once (`_stop_rig`: the capture is aborted, no further frame is taken, the
        turntable stops and needs homing, the lights go off) and the capture fails with the
        e-stop as the reason. What it took is kept in ``capture-failed-<n>/``, its capture.json
        ``status: "aborted"``."""
        tripped, done, lock = threading.Event(), threading.Event(), threading.Lock()
        why: list[str] = []
        watch_s = float(getattr(self.settings, "estop_watch_s", ESTOP_WATCH_S))

        def trip(flag: dict[str, Any]) -> None:
            with lock:
                if tripped.is_set():
                    return
                why.append(str(flag.get("reason") or "engaged"))
                tripped.set()
            self._stop_rig(_estop_reason(flag))
            self._estop_handled = True

        def watch_flag() -> None:
            while not done.is_set():
                try:
                    flag = self.store.flag("estop")
                    if flag is not None:
                        trip(flag)
                        return
                except Exception:  # noqa: BLE001 - the watch must outlive a database hiccup
                    log.exception("e-stop watch")
                done.wait(watch_s)

        def watch_input() -> None:
            while not done.wait(watch_s) and not tripped.is_set():
                try:
                    if self._estop_input_engaged():
                        trip({"reason": HARDWARE_ESTOP_REASON})
                        return
                except Exception:  # noqa: BLE001
                    log.exception("e-stop input watch")

        # A worker that only captures hands no frames on: the stages after it run elsewhere.
        self._with_rig(lambda rig: setattr(rig, "keep_frames", self.role == "all"))
        self._with_rig(lambda rig: rig.arm_abort())      # an e-stop from now on aborts this capture
        watchers = [threading.Thread(target=watch_flag, daemon=True, name="estop-watch"),
                    threading.Thread(target=watch_input, daemon=True, name="estop-input-watch")]
        for w in watchers:
            w.start()
        aborted: CaptureAborted | None = None
        try:
            st.run(job_dir, self.settings)
        except CaptureAborted as exc:
            aborted = exc
        finally:
            done.set()
            for w in watchers:
                w.join(timeout=5)
        if aborted is not None:
            if not tripped.is_set() and self._estop_input_engaged():
                trip({"reason": HARDWARE_ESTOP_REASON})   # cut short by the box's input
            if not tripped.is_set():
                raise aborted
            kept = getattr(aborted, "kept", None)
            where = f"kept in {Path(kept).name}/" if kept is not None else "kept"
            raise EstopEngaged(f"the e-stop was engaged during the capture ({why[0]}): the rig was stopped and the "
                               f"capture aborted; the {len(aborted.captured)} views taken are {where} (capture.json "
                               f"status aborted); clear the e-stop and retry") from aborted
        if tripped.is_set():       # engaged as the capture finished: it is kept, not used
            n = 1 + sum(1 for _ in job_dir.glob("capture-failed-*"))
            if (job_dir / "capture").is_dir():
                (job_dir / "capture").rename(job_dir / f"capture-failed-{n}")
                _mark_aborted(job_dir / f"capture-failed-{n}" / "capture.json", _estop_reason({"reason": why[0]}))
            raise EstopEngaged(f"the e-stop was engaged as the capture finished ({why[0]}): the rig was stopped, "
                               f"the capture is kept in capture-failed-{n}/; clear the e-stop and retry")


def _estop_reason(flag: dict[str, Any]) -> str:
    """The abort reason of an engaged e-stop (its flag in the store)."""
    return f"e-stop: {flag.get('reason') or 'engaged'}"


def _mark_aborted(capture_json: Path, reason: str) -> None:
    """Mark a capture that finished as the e-stop was engaged as aborted (all its views kept)."""
    try:
        meta = json.loads(capture_json.read_text())
        meta.update(status="aborted", error=f"aborted as the capture finished: {reason}",
                    aborted={"reason": reason, "while": "finishing the capture", "not_collected": []})
        write_json(capture_json, meta)
    except (OSError, ValueError):
        log.exception("marking %s aborted", capture_json)


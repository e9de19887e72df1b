"""The rig's real-time loop: the control loop at the sensor rate on a monotonic clock, with
deadline accounting and watchdogs that close the gripper on any fault.

Per tick: the newest tactile frame, one :class:`fusion.control.ControlLoop` step (estimate and
decision), the position command if there is one, the gripper's status. The watchdogs — a stale or
frozen tactile stream, a non-finite estimate, an inconsistent filter (its NIS gate tripping tick
after tick), a gripper fault, any exception, Ctrl-C — each end the trial with the gripper commanded
closed and the reason recorded, in the result and, with a recorder, in the recording (which keeps
every frame already written whatever happens). The recording's camera angle is 0 (no camera is
wired into the loop yet); its estimates are the controller's.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import time
from collections.abc import Callable

import numpy as np

from fusion.control.loop import ControlLoop
from fusion.data.gripper_counts import DATASHEET, CountsScale
from fusion.hw.papillarray import TactileFrame
from fusion.hw.ports import GripperPort, TactilePort
from fusion.hw.recorder import TrialRecorder
from fusion.hw.robotiq import GripperFault


class Watchdog(enum.Enum):
    """Why a trial was stopped early (the gripper was closed)."""

    STALE_TACTILE = "stale-tactile"  # no fresh frame for longer than allowed
    FROZEN_TACTILE = "frozen-tactile"  # the same frame again and again
    NON_FINITE_ESTIMATE = "non-finite-estimate"
    INCONSISTENT_FILTER = "inconsistent-filter"  # the NIS gate rejected too many frames in a row
    GRIPPER_FAULT = "gripper-fault"
    EXCEPTION = "exception"
    INTERRUPTED = "interrupted"  # Ctrl-C


@dataclasses.dataclass(frozen=True)
class WatchdogConfig:
    """Bounds, in ticks at the loop's rate unless given in seconds."""

    stale_after_s: float = 0.1
    max_repeated_frames: int = 10
    max_gated_in_a_row: int = 30


class _Stop(Exception):
    def __init__(self, why: Watchdog, detail: str) -> None:
        super().__init__(detail)
        self.why, self.detail = why, detail


@dataclasses.dataclass(frozen=True)
class RigResult:
    """How the trial ended: ``stopped_by`` None when it ran to its end; tick times (ms, the loop's
    own work per tick: sensor read, estimate, decision, gripper I/O) and how many ticks' deadlines
    were missed; ``tick_s`` every tick's time (s); ``started_s`` the clock's reading at t = 0."""

    stopped_by: Watchdog | None
    detail: str
    n_ticks: int
    missed_ticks: int
    tick_ms_p50: float
    tick_ms_p99: float
    tick_s: tuple[float, ...] = ()
    started_s: float = 0.0


class RigLoop:
    """One pivot on the rig (or on stand-ins of its devices): hold, loosen, control, settle."""

    def __init__(self, *, loop: ControlLoop, gripper: GripperPort, sensor: TactilePort, rate_hz: float = 60.0,
                 watchdogs: WatchdogConfig = WatchdogConfig(), recorder: TrialRecorder | None = None,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                 scale: CountsScale = DATASHEET) -> None:
        self.loop, self.gripper, self.sensor = loop, gripper, sensor
        self.scale = scale  # counts → recorded jaw width (mm)
        self.period = 1.0 / rate_hz
        self.watchdogs, self.recorder = watchdogs, recorder
        self.clock, self.sleep = clock, sleep
        self._last: tuple[float, np.ndarray] | None = None  # the last frame's time and values
        self._repeats = 0
        self._gated = 0
        self._command = 0
        self._loosened = False

    def run(self, *, start_counts: int, loosen_counts: int, hold_s: float, settle_s: float, max_s: float) -> RigResult:
        """Hold at ``start_counts`` for ``hold_s``, loosen to ``loosen_counts``, let the control
        loop decide until it has finished and ``settle_s`` more, at most ``max_s`` in all."""
        stopped_by, detail, work_s, missed = None, "", [], 0
        self._command = start_counts
        self.gripper.move(start_counts)
        t0 = self.clock()
        deadline, finished_at = t0, None
        try:
            while True:
                now = self.clock()
                t = now - t0
                if t >= max_s or (finished_at is not None and t - finished_at >= settle_s):
                    break
                start = self.clock()
                self._tick(t, control=t >= hold_s, loosen_counts=loosen_counts)
                if self.loop.finished and finished_at is None:
                    finished_at = t
                work_s.append(self.clock() - start)
                deadline += self.period
                late = self.clock() - deadline
                if late > 0:
                    skipped = int(late // self.period) + 1
                    missed += skipped
                    deadline += skipped * self.period
                self.sleep(max(deadline - self.clock(), 0.0))
        except _Stop as stop:
            stopped_by, detail = stop.why, stop.detail
        except GripperFault as fault:
            stopped_by, detail = Watchdog.GRIPPER_FAULT, str(fault)
        except KeyboardInterrupt:
            stopped_by, detail = Watchdog.INTERRUPTED, "interrupted (Ctrl-C)"
        except Exception as err:  # noqa: BLE001 — any fault must close the gripper
            stopped_by, detail = Watchdog.EXCEPTION, f"{type(err).__name__}: {err}"
        finally:
            self._close_safely()
            if self.recorder is not None and stopped_by is not None:
                self.recorder.event(name=f"watchdog_{stopped_by.value}_s", t_s=self.clock() - t0)
        ms = 1000.0 * np.array(work_s) if work_s else np.array([math.nan])
        return RigResult(stopped_by=stopped_by, detail=detail, n_ticks=len(work_s), missed_ticks=missed,
                         tick_ms_p50=float(np.percentile(ms, 50)), tick_ms_p99=float(np.percentile(ms, 99)),
                         tick_s=tuple(work_s), started_s=t0)

    def _tick(self, t: float, *, control: bool, loosen_counts: int) -> None:
        frame = self._frame(t)
        if control and not self._loosened:
            self._send(loosen_counts, t)
            self._loosened = True
        command = self.loop.tick(t_s=t, frame=frame.values, gripper_cmd=self._command, control=control)
        tick = self.loop.ticks[-1]
        if not all(math.isfinite(v) for v in (tick.alpha_deg, tick.omega_deg_s, tick.alpha_std_deg)):
            raise _Stop(Watchdog.NON_FINITE_ESTIMATE, f"non-finite estimate at t = {t:.3f} s")
        self._gated = self._gated + 1 if self.loop.estimator.gated else 0
        if self._gated > self.watchdogs.max_gated_in_a_row:
            raise _Stop(Watchdog.INCONSISTENT_FILTER,
                        f"the filter rejected {self._gated} frames in a row (NIS gate) at t = {t:.3f} s")
        if command is not None:
            self._send(command, t)
        status = self.gripper.status()  # raises GripperFault
        if self.recorder is not None:
            self.recorder.frame(t_s=t, tactile=frame.values, gripper_pos=status.position,
                                gripper_cmd=self._command, width_mm=self.scale.width_of(status.position), alpha_cam_deg=0.0)
            self.recorder.estimate(t_s=t, alpha_deg=tick.alpha_deg, omega_deg_s=tick.omega_deg_s,
                                   alpha_std_deg=tick.alpha_std_deg, omega_std_deg_s=tick.omega_std_deg_s)

    def _send(self, counts: int, t: float) -> None:
        self.gripper.move(int(counts))
        self._command = int(counts)
        if self.recorder is not None:
            self.recorder.command(t_s=t, position_counts=int(counts), speed=0, force=0)

    def _frame(self, t: float) -> TactileFrame:
        frame = self.sensor.latest(now_s=self.clock())
        w = self.watchdogs
        if frame is None or frame.age_s > w.stale_after_s:
            age = "no frame" if frame is None else f"the newest frame is {frame.age_s * 1000:.0f} ms old"
            raise _Stop(Watchdog.STALE_TACTILE, f"tactile data stale at t = {t:.3f} s: {age}")
        if self._last is not None and frame.t_s == self._last[0] and np.array_equal(frame.values, self._last[1]):
            self._repeats += 1
            if self._repeats > w.max_repeated_frames:
                raise _Stop(Watchdog.FROZEN_TACTILE, f"the same tactile frame {self._repeats} ticks in a row")
        else:
            self._repeats = 0
        self._last = (frame.t_s, frame.values)
        return frame

    def _close_safely(self) -> None:
        """Close the gripper whatever state the link is in (a failed close is reported, not raised)."""
        try:
            self.gripper.close()
        except Exception:  # noqa: BLE001 — nothing more the loop can do; the result says why it stopped
            pass

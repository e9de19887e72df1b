"""The rig's real-time loop: the control loop at the sensor rate on a monotonic clock, with
deadline accounting and watchdogs that close the gripper on any fault.

Per tick: the newest tactile frame, one :class:`fusion.control.ControlLoop` step (estimate and
decision), the position command if there is one, the gripper's status. The watchdogs (:class:`Watchdog`)
— a stale or frozen tactile stream, a channel that stays non-finite, a non-finite estimate or
variance, an inconsistent filter (its NIS gate tripping tick after tick), a stalled tick, a gripper
fault, a failing Modbus link, any exception, SIGINT (Ctrl-C), SIGTERM — each end the trial with the
gripper closed and the reason recorded, in the result and, with a recorder, in the recording (which
keeps every frame already written whatever happens). Every trial ends with
:meth:`RobotiqGripper.secure_close`: the close is read back from the gripper (a faulted one
re-activated first), retried, and a close that could not be confirmed is reported in the result
(``closed``, ``detail``) and the recording (``close_unconfirmed_s``). A frame with a non-finite
channel is not recorded (trial files refuse them); the estimator treats it as dropped. The
recording's camera angle is 0 (no camera is wired into the loop yet); its estimates are the
controller's.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np

from fusion.control.loop import ControlLoop, NonFiniteEstimate
from fusion.data.channels import CHANNELS
from fusion.data.gripper_counts import DATASHEET, CountsScale
from fusion.hw.papillarray import TactileFrame
from fusion.hw.ports import GripperPort, TactilePort
from fusion.hw.recorder import RecordingError, TrialRecorder
from fusion.hw.robotiq import GripperFault, RobotiqCommError, RobotiqTimeout

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Watchdog(enum.Enum):
    """Why a trial was stopped early (the gripper was closed)."""

    STALE_TACTILE = "stale-tactile"  # no fresh frame for longer than allowed
    FROZEN_TACTILE = "frozen-tactile"  # the same values again and again
    NON_FINITE_TACTILE = "non-finite-tactile"  # frames with a NaN or infinite channel, too many in a row
    NON_FINITE_ESTIMATE = "non-finite-estimate"  # α, ω or either's standard deviation
    INCONSISTENT_FILTER = "inconsistent-filter"  # the NIS gate rejected too many frames in a row
    STALLED_TICK = "stalled-tick"  # a tick ended too long past its deadline
    GRIPPER_FAULT = "gripper-fault"
    GRIPPER_LINK = "gripper-link"  # no answer, a broken link or a stray answer on the Modbus link
    EXCEPTION = "exception"
    INTERRUPTED = "interrupted"  # SIGINT (Ctrl-C)
    TERMINATED = "terminated"  # SIGTERM


@dataclasses.dataclass(frozen=True)
class WatchdogConfig:
    """Bounds, in ticks at the loop's rate unless given in seconds; ``close_attempts``: how many
    times the final close is tried before it is reported unconfirmed."""

    stale_after_s: float = 0.1
    max_repeated_frames: int = 10
    max_non_finite_frames: int = 5
    max_gated_in_a_row: int = 30
    max_late_s: float = 0.1
    close_attempts: int = 3

    def __post_init__(self) -> None:
        bad = [f"{f.name} = {getattr(self, f.name)!r}" for f in dataclasses.fields(self)
               if not getattr(self, f.name) > 0 or (f.type == "int" and not isinstance(getattr(self, f.name), int))]
        if bad:
            raise ValueError(f"watchdog bounds must be positive (counts whole numbers), got {', '.join(bad)}")


class _Stop(Exception):
    def __init__(self, why: Watchdog, detail: str) -> None:
        super().__init__(detail)
        self.why, self.detail = why, detail


class _Signal(KeyboardInterrupt):
    """SIGINT or SIGTERM, raised into the loop (a KeyboardInterrupt, so that nothing in a tick takes it for an error)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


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
    closed: bool = True  # the gripper confirmed the final close (``detail`` says why not)
    interrupted: bool = False  # SIGINT or SIGTERM came: whoever runs trials should stop after this one

    @property
    def failed(self) -> bool:
        return self.stopped_by is not None or not self.closed


class TrialInterrupted(KeyboardInterrupt):
    """A trial ended by SIGINT or SIGTERM, the gripper closed: raised by whoever runs trials (HIL,
    the rig's command) to end the run. ``result`` is the interrupted trial's, ``outcome`` whatever
    else its runner made of it (HIL: the scored trial)."""

    def __init__(self, result: RigResult, *, outcome: object = None) -> None:
        super().__init__(result.detail)
        self.result, self.outcome = result, outcome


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
        self._last: np.ndarray | None = None  # the last frame's values
        self._repeats = 0
        self._non_finite = 0
        self._gated = 0
        self._command = 0
        self._loosened = False
        self._closing = False
        self._deferred: list[int] = []  # signals that came while the gripper was being closed

    def run(self, *, start_counts: int, loosen_counts: int, hold_s: float, settle_s: float, max_s: float) -> RigResult:
        """Hold at ``start_counts`` for ``hold_s``, loosen to ``loosen_counts``, let the control
        loop decide until it has finished and ``settle_s`` more, at most ``max_s`` in all; then
        close. SIGINT and SIGTERM end the trial the same way (``interrupted`` in the result)."""
        stopped_by, detail, work_s, missed, signum = None, "", [], 0, None
        self._command = start_counts
        t0 = self.clock()
        with self._signals_raise():
            try:
                self.gripper.move(start_counts)
                deadline, finished_at = t0, None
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
                    if late > self.watchdogs.max_late_s:
                        raise _Stop(Watchdog.STALLED_TICK, f"the tick at t = {t:.3f} s ended {late * 1000:.0f} ms past "
                                    f"its deadline (at most {self.watchdogs.max_late_s * 1000:.0f} ms)")
                    if late > 0:
                        skipped = int(late // self.period) + 1
                        missed += skipped
                        deadline += skipped * self.period
                    self.sleep(max(deadline - self.clock(), 0.0))
            except _Stop as stop:
                stopped_by, detail = stop.why, stop.detail
            except NonFiniteEstimate as err:
                stopped_by, detail = Watchdog.NON_FINITE_ESTIMATE, str(err)
            except GripperFault as fault:
                stopped_by, detail = Watchdog.GRIPPER_FAULT, str(fault)
            except (RobotiqCommError, RobotiqTimeout) as err:
                stopped_by, detail = Watchdog.GRIPPER_LINK, f"{type(err).__name__}: {err}"
            except _Signal as sig:
                signum = sig.signum
                stopped_by = Watchdog.INTERRUPTED if signum == signal.SIGINT else Watchdog.TERMINATED
                detail = f"interrupted by {sig}"
            except KeyboardInterrupt:
                signum, stopped_by, detail = signal.SIGINT, Watchdog.INTERRUPTED, "interrupted (Ctrl-C)"
            except Exception as err:  # noqa: BLE001 — any fault must close the gripper
                stopped_by, detail = Watchdog.EXCEPTION, f"{type(err).__name__}: {err}"
            finally:
                self._closing = True  # a signal from here on waits for the close
                not_closed = self._close_safely()
        t_end = self.clock() - t0
        if stopped_by is not None:
            detail += self._event(f"watchdog_{stopped_by.value}_s", t_end)
        if not_closed:
            detail = "; ".join(filter(None, (detail, f"the close was not confirmed: {not_closed}")))
            detail += self._event("close_unconfirmed_s", t_end)
        if self._deferred:
            detail = "; ".join(filter(None, (detail, f"{signal.Signals(self._deferred[0]).name} came during the close")))
        ms = 1000.0 * np.array(work_s) if work_s else np.array([math.nan])
        return RigResult(stopped_by=stopped_by, detail=detail, n_ticks=len(work_s), missed_ticks=missed,
                         tick_ms_p50=float(np.percentile(ms, 50)), tick_ms_p99=float(np.percentile(ms, 99)),
                         tick_s=tuple(work_s), started_s=t0, closed=not not_closed,
                         interrupted=signum is not None or bool(self._deferred))

    @contextlib.contextmanager
    def _signals_raise(self) -> Iterator[None]:
        """While the trial runs, SIGINT and SIGTERM raise into it (signals reach the main thread
        only); once it is closing they wait, so that nothing cuts the close short. The previous
        handlers come back at the end."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def handler(signum: int, frame: object) -> None:
            if self._closing:
                self._deferred.append(signum)
                return
            raise _Signal(signum)

        previous = {s: signal.signal(s, handler) for s in _SIGNALS}
        try:
            yield
        finally:
            for s, h in previous.items():
                signal.signal(s, h)

    def _event(self, name: str, t_s: float) -> str:
        """Record event ``name``; '' or, when the recording itself is what failed, a note saying so."""
        if self.recorder is None:
            return ""
        try:
            self.recorder.event(name=name, t_s=t_s)
        except (RecordingError, OSError, ValueError) as err:
            return f" (not recorded: {type(err).__name__}: {err})"
        return ""

    def _tick(self, t: float, *, control: bool, loosen_counts: int) -> None:
        frame = self._frame(t)
        if control and not self._loosened:
            self._send(loosen_counts, t)
            self._loosened = True
        command = self.loop.tick(t_s=t, frame=frame.values, gripper_cmd=self._command, control=control)
        tick = self.loop.ticks[-1]
        self._gated = self._gated + 1 if self.loop.estimator.gated else 0
        if self._gated > self.watchdogs.max_gated_in_a_row:
            raise _Stop(Watchdog.INCONSISTENT_FILTER,
                        f"the filter rejected {self._gated} frames in a row (NIS gate) at t = {t:.3f} s")
        if command is not None:
            self._send(command, t)
        status = self.gripper.status()  # raises GripperFault
        if self.recorder is not None:
            if self._non_finite == 0:
                self.recorder.frame(t_s=t, tactile=frame.values, gripper_pos=status.position,
                                    gripper_cmd=self._command, width_mm=self.scale.width_of(status.position),
                                    alpha_cam_deg=0.0)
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
        # A live sensor's noise never repeats all 142 channels: equal values are a frozen stream, whatever their stamps.
        if self._last is not None and np.array_equal(frame.values, self._last):
            self._repeats += 1
            if self._repeats > w.max_repeated_frames:
                raise _Stop(Watchdog.FROZEN_TACTILE, f"the same tactile values {self._repeats} ticks in a row at t = {t:.3f} s")
        else:
            self._repeats = 0
        self._last = frame.values
        bad = ~np.isfinite(frame.values)
        self._non_finite = self._non_finite + 1 if bad.any() else 0
        if self._non_finite > w.max_non_finite_frames:
            names = ", ".join(CHANNELS[i] for i in np.flatnonzero(bad)[:4]) + (", …" if bad.sum() > 4 else "")
            raise _Stop(Watchdog.NON_FINITE_TACTILE, f"{self._non_finite} tactile frames in a row with non-finite "
                        f"channels ({names}) at t = {t:.3f} s")
        return frame

    def _close_safely(self) -> str:
        """Close the gripper and read back that it took the close, whatever state the link is in:
        '' once confirmed, else why not (reported by the caller, never raised)."""
        try:
            self.gripper.secure_close(attempts=self.watchdogs.close_attempts)
        except Exception as err:  # noqa: BLE001 — the result and the recording say the close was not confirmed
            return f"{type(err).__name__}: {err}"
        return ""

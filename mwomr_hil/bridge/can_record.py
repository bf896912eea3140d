"""The bridge's CAN traffic as messages: batches of frames for the trial's MCAP.

:class:`CanFrameRecorder` is a python-can :class:`can.Listener`: the CAN backend hands it
every frame it hands its ``--can-log`` writer (each frame sent, each frame of the MCU
received, each error frame; :meth:`mwomr_hil.bridge.can_backend.CanBackend.add_listener`).
It keeps them and hands a :class:`~mwomr_hil.msgs.types.CanFrames` batch to its ``sink``
(the bridge node publishes it on ``bridge/can``) when :meth:`poll` finds ``period_s`` gone
since the last batch, on :meth:`flush`, and on :meth:`close`; so the message rate is
1 / ``period_s`` (20 Hz at the default 50 ms), not the bus's ~900 frames/s.

A frame's ``t_ns`` is the host wall clock when the backend handed it over, taken under the
recorder's lock and never below the previous frame's: the frames of all batches are in
one non-decreasing time order, on the clock of the MCAP ``log_time``. (The interface's own
receive stamps are in the ``--can-log`` file.) Each frame carries its DBC message name (a
dict lookup); the signals are not decoded here (cantools costs ~10 us a frame): decode
``data`` with the DBC offline.

At most ``max_frames`` wait between two batches; beyond that frames are counted in the next
batch's ``dropped`` and not kept.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import can

from ..msgs.codec import ns_to_time
from ..msgs.types import CanFrame, CanFrames
from .protocol import Protocol

#: [s] default batch period
DEFAULT_PERIOD_S = 0.05
#: frames kept between two batches at most (~10 s of the protocol's traffic)
DEFAULT_MAX_FRAMES = 10_000


class CanFrameRecorder(can.Listener):
    """Collects frames (python-can listener) and hands them over in batches.

    Parameters
    ----------
    channel
        The bus, as the batches name it (``CanBackend.channel_info``).
    protocol
        For the frames' DBC message names (None: no names).
    sink
        Called with each batch, outside the recorder's lock; settable later (frames wait).
    period_s
        [s] :meth:`poll` hands a batch over when this long has passed since the last one.
    max_frames
        Frames kept between two batches at most.
    wall_ns, mono_ns
        Clocks (frame stamps, batch period); injectable for tests.
    """

    def __init__(self, channel: str = "", protocol: Protocol | None = None,
                 sink: Callable[[CanFrames], None] | None = None, *,
                 period_s: float = DEFAULT_PERIOD_S, max_frames: int = DEFAULT_MAX_FRAMES,
                 wall_ns: Callable[[], int] = time.time_ns,
                 mono_ns: Callable[[], int] = time.monotonic_ns) -> None:
        if not (isinstance(period_s, (int, float)) and period_s > 0):
            raise ValueError(f"CAN record period_s = {period_s!r}: must be a number > 0 [s]")
        if type(max_frames) is not int or max_frames < 1:
            raise ValueError(f"CAN record max_frames = {max_frames!r}: must be an integer > 0")
        self.channel = channel
        self.sink = sink
        self.period_ns = int(period_s * 1e9)
        self.max_frames = max_frames
        self.wall_ns = wall_ns
        self.mono_ns = mono_ns
        self._names = ({m.frame_id: m.name for m in protocol.db.messages}
                       if protocol is not None else {})
        self._lock = threading.Lock()  # the frame buffer
        self._flush_lock = threading.Lock()  # batches reach the sink in order
        self._frames: list[CanFrame] = []
        self._dropped = 0
        self._last_t = 0
        self._last_flush = mono_ns()
        self._closed = False
        #: frames recorded / batches handed over / frames dropped, since the start
        self.frames_total = 0
        self.batches_total = 0
        self.dropped_total = 0

    # ---------------------------------------------------------------- python-can listener
    def on_message_received(self, msg: can.Message) -> None:
        data = bytes(msg.data)
        with self._lock:
            if self._closed:
                return
            if len(self._frames) >= self.max_frames:
                self._dropped += 1
                self.dropped_total += 1
                return
            t = max(self.wall_ns(), self._last_t)
            self._last_t = t
            aid = int(msg.arbitration_id)
            self._frames.append(CanFrame(
                t_ns=t, id=aid, extended=bool(msg.is_extended_id), rx=bool(msg.is_rx),
                dlc=int(msg.dlc), data=data.hex(), error=bool(msg.is_error_frame),
                name="" if msg.is_extended_id else self._names.get(aid, "")))
            self.frames_total += 1

    def stop(self) -> None:
        """python-can's listener ``stop``: same as :meth:`close`."""
        self.close()

    # --------------------------------------------------------------------------- batches
    @property
    def pending(self) -> int:
        """Frames waiting for the next batch."""
        with self._lock:
            return len(self._frames)

    def poll(self) -> bool:
        """Hand a batch over if ``period_s`` has passed since the last one; True if it did."""
        if self.mono_ns() - self._last_flush < self.period_ns:
            return False
        return self.flush()

    def flush(self) -> bool:
        """Hand the waiting frames over now (nothing if none and none dropped, or no sink
        yet: they wait); True if a batch went to the sink."""
        with self._flush_lock:
            self._last_flush = self.mono_ns()
            if self.sink is None:
                return False
            with self._lock:
                frames, dropped = self._frames, self._dropped
                if not frames and not dropped:
                    return False
                self._frames, self._dropped = [], 0
            t0 = frames[0].t_ns if frames else self._last_t
            self.sink(CanFrames(timestamp=ns_to_time(t0), seq=0, channel=self.channel,
                                frames=frames, dropped=dropped))
            self.batches_total += 1
            return True

    def close(self) -> bool:
        """Stop collecting and hand the rest over (True if a batch went). Safe twice."""
        with self._lock:
            self._closed = True
        return self.flush()

    def health(self) -> dict[str, int]:
        return {"can_record_frames": self.frames_total, "can_record_batches":
                self.batches_total, "can_record_dropped": self.dropped_total}

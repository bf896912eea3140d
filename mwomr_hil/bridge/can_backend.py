"""CAN backend: any python-can interface (socketcan, slcan, pcan, kvaser, gs_usb, udp_multicast...).

The bus is opened with python-can's usual configuration: ``interface``, ``channel``,
``bitrate`` and any other keyword are passed to :func:`can.Bus`; what is not given comes
from python-can's config file or environment (``CAN_INTERFACE``, ``CAN_CHANNEL``,
``CAN_BITRATE``, ``~/.canrc``). Across processes on one machine use ``udp_multicast``; it
delivers a sender's own frames back to it, which the direction filter of
:class:`~mwomr_hil.bridge.backend.DriverBackend` drops.

Optionally every frame sent and received is logged with python-can's writers (the file
extension chooses: ``.blf``, ``.asc``, ``.log``, ``.csv``, ``.trc``...), and handed to any
further python-can listener added with :meth:`CanBackend.add_listener` (the bridge's
``--can-record``: :class:`~mwomr_hil.bridge.can_record.CanFrameRecorder`).
"""

from __future__ import annotations

import threading
import time
from typing import Any

import can

from .backend import DriverBackend
from .errors import BackendInitializationError, BackendOperationError
from .protocol import Frame


#: consecutive receive errors after which the bus counts as failed (then: reopen)
MAX_BAD_IN_A_ROW = 5


class CanBackend(DriverBackend):
    """Protocol frames over a python-can bus.

    Keyword arguments
    -----------------
    interface, channel, bitrate : optional
        As for :func:`can.Bus`; None means python-can's configuration decides.
    log_file : str, optional
        Log every sent and received frame with :class:`can.Logger` (BLF, ASC, ...).
    **bus_kwargs
        Passed to :func:`can.Bus` (e.g. ``port`` for udp_multicast, ``fd``, ``data_bitrate``).
    """

    name = "can"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._added: list[can.Listener] = []  # add_listener; kept across reopen
        self._logger_kept: Any = None  # the --can-log writer, kept across reopen
        self._bad_in_a_row = 0  # receive errors in a row (a run of them: reopen)
        #: the log writer and the listeners are fed from two threads (frames sent by the node
        #: thread, received by the I/O loop); python-can's writers are not thread-safe
        self._tap_lock = threading.Lock()
        super().__init__(*args, **kwargs)  # opens the bus

    def _open_internal(self) -> None:
        kw = dict(self._kwargs)
        self.log_file: str | None = kw.pop("log_file", None)
        bus_kw = {k: v for k, v in kw.items() if v is not None}
        filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(self.rx_ids)]
        try:
            self.bus: can.BusABC = can.Bus(can_filters=filters, **bus_kw)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise BackendInitializationError(
                f"cannot open CAN bus {bus_kw or '(python-can configuration)'}: {exc}. "
                f"Check interface/channel/bitrate (python-can docs, 'Configuration')") from exc
        self._logger: Any = None
        if self.log_file and self._logger_kept is None:
            try:
                self._logger_kept = can.Logger(self.log_file)
            except Exception as exc:
                self.bus.shutdown()
                raise BackendInitializationError(
                    f"cannot open CAN log {self.log_file!r}: {exc} (python-can writes .blf, "
                    f".asc, .log, .csv, .trc ...)") from exc
        self._logger = self._logger_kept
        info = str(getattr(self.bus, "channel_info", "unknown"))
        if info in ("", "unknown"):
            info = ":".join(str(bus_kw[k]) for k in ("interface", "channel", "port")
                            if k in bus_kw) or "python-can default"
        self._channel_info = info

    def _send_internal(self, frame: Frame) -> None:
        msg = can.Message(arbitration_id=frame.arbitration_id, data=frame.data,
                          is_extended_id=False, timestamp=time.time(), is_rx=False)
        with self._tap_lock:
            for listener in self._added:  # before the bus has it: causal order
                listener.on_message_received(msg)
        try:
            self.bus.send(msg, timeout=0.05)
        except can.CanError as exc:
            raise BackendOperationError(
                f"CAN send of 0x{frame.arbitration_id:x} failed on {self._channel_info}: {exc}"
                f" (bus-off, no other node acknowledging, or the TX queue is full)") from exc
        if self._logger is not None:
            with self._tap_lock:
                self._logger.on_message_received(msg)

    def add_listener(self, listener: can.Listener) -> None:
        """Hand every frame the log gets (sent, received from the other node, error frames)
        to ``listener.on_message_received`` too, from now on and across :meth:`reopen`. A
        frame to send reaches it just *before* the bus (so a reply the listener gets later
        is later in its order; a failed send is in the bridge's ``send_error`` count), where
        the log gets it after. The caller stops it (:meth:`shutdown` stops only the log)."""
        self._added.append(listener)

    def _tap(self, msg: can.Message) -> None:
        with self._tap_lock:
            if self._logger is not None:
                self._logger.on_message_received(msg)
            for listener in self._added:
                listener.on_message_received(msg)

    @property
    def channel_info(self) -> str:
        """The bus, e.g. ``udp_multicast:239.74.163.2:43113`` or python-can's channel_info."""
        return self._channel_info

    def _recv_internal(self, timeout: float | None) -> Frame | None:
        try:
            msg = self.bus.recv(timeout)
        except can.CanError as exc:
            # one bad datagram / driver hiccup is counted; a run of them means the bus or
            # the adapter is gone, which the bridge recovers from by reopening
            self._bad_in_a_row += 1
            self._count("recv_error", str(exc))
            if self._bad_in_a_row >= MAX_BAD_IN_A_ROW:
                self._bad_in_a_row = 0
                raise BackendOperationError(
                    f"CAN receive failed {MAX_BAD_IN_A_ROW} times in a row on "
                    f"{self._channel_info}: {exc}") from exc
            return None
        self._bad_in_a_row = 0
        if msg is None:
            return None
        if msg.is_error_frame:
            self._count("error_frame", f"error frame 0x{msg.arbitration_id:x}")
            self._tap(msg)
            return None
        if msg.is_extended_id or msg.is_remote_frame or msg.is_fd:
            return Frame(0x800 | (msg.arbitration_id & 0x7FF), b"")  # not ours: filtered
        if msg.arbitration_id not in self.rx_ids:
            return Frame(msg.arbitration_id, b"")  # own echo or another node's: filtered
        self._tap(msg)
        return Frame(msg.arbitration_id, bytes(msg.data), msg.timestamp)

    def _close_internal(self) -> None:
        try:
            self.bus.shutdown()
        except Exception:
            pass

    def shutdown(self) -> None:
        super().shutdown()
        with self._tap_lock:
            logger = self._logger_kept
            self._logger_kept = None
            self._logger = None
        if logger is not None:
            try:
                logger.stop()
            except Exception:
                pass

    def _health_internal(self) -> dict[str, Any]:
        return {"bus_state": self.bus_state() if self._open else "closed",
                "channel": self._channel_info}

    def bus_state(self) -> str:
        """python-can's bus state ("active", "passive", "error") or "unknown"."""
        try:
            return self.bus.state.name.lower()
        except (NotImplementedError, AttributeError):
            return "unknown"
